"""UCN on the main job's data: the same RGB-D embedding backbone (configs/synthetic/
msmformer_rgbd.py) trained with the metric-learning loss and clustered by vMF mean shift (no
decoder). Two uses:
  - stage 1 of the main job: tools/train_net.py trains it first (train.pretrain of
    msmformer_rgbd.py, with that config's backbone and data, for its PRETRAIN_ITERS);
  - the UCN baseline of the ablation: trained alone for the main job's two stages together
    (PRETRAIN_ITERS + ITERS iterations, the same batch, optimiser and data).
The UCN settings are those of configs/tabletop/ucn_rgbd.py."""
from ..tabletop.ucn_rgbd import model
from .msmformer_rgbd import ITERS, PRETRAIN_ITERS, dataloader, demo, lr_multiplier, optimizer, train
from .msmformer_rgbd import model as _msm

model.backbone = _msm.backbone
model.pixel_mean = _msm.pixel_mean
# mean shift iterates on a random subset of pixels (all pixels still get a label)
model.max_pixels = 4096
model.depth_filter_threshold = None  # synthetic depth has no holes
model.seed = 0
train.output_dir = "./output/synthetic_ucn_rgbd"
train.pretrain = None  # UCN is the main job's stage 1: it has none of its own
# the ablation's budget: as many iterations as the main job's two stages together
train.max_iter = PRETRAIN_ITERS + ITERS
