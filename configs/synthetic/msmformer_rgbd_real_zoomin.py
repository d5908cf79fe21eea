"""The zoom-in network of msm-segment (MSMFormer's second stage, sized for a CPU): the
real-frames model (configs/synthetic/msmformer_rgbd_real.py) fine-tuned on 128 x 128 crops
around single objects of the physics scenes.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_zoomin.py

It starts from the shipped real-frames model (``train.init_checkpoint``; ``--weights FILE``
starts it from another) with the same architecture, so the crops are the only change: each
training sample is a square around one random object of a 240 x 320 physics view, padded by
uniform(0.05, 0.5) of its side and resized to 128 x 128 (msm_plugin.data.transforms.zoom_in_crop),
so every object fills the crop whatever its size in the frame. The test set is crops of the
held-out scenes, made the same way with the test mapper's fixed seed.

At test time msm_plugin.modeling.zoom_in.ZoomInRefiner runs it on a 96 x 96 crop of each
first-stage object (cut from the frame at 240 x 320, as the first stage sees it) and pastes the
crops back, before the edge and table refiners. Its second stage
(configs/synthetic/msmformer_rgbd_real_zoomin_96.py) trains it on at 96 x 96; that network is
shipped beside the first stage (msm_plugin/model_zoo/real_msmformer_rgbd_zoomin.*) and msm-segment
runs it by default
(``--no-zoom-in`` leaves it out); a zoom-in network of your own:

    msm-segment --input-dir FRAMES --output out/ --refine \\
        --refine-config-file configs/synthetic/msmformer_rgbd_real_zoomin.py \\
        --refine-weights output/synthetic_msmformer_rgbd_real_zoomin/model_final.pth

Measured time and metrics: docs/RESULTS.md.
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.model_zoo import STAGE1_WEIGHTS
from msm_plugin.modeling.test_time import TestTimeWrapper

from .msmformer_rgbd_real import dataloader, lr_multiplier, optimizer, train
from .msmformer_rgbd_real import model as _wrapper

CROP = 128  # training crops; a multiple of the model's size divisibility (32): no padding
# msm-segment's crops: 0.56x the pixels and about 0.6x the time of 128 x 128 ones, with scores
# within a point (docs/RESULTS.md); the network is fully convolutional up to its queries
TEST_CROP = 96
ITERS = 2000

# The network at msm-segment's crop size, without refiners: the Predictor makes
# ZoomInRefiner's crops at this input size (the test set's 128 x 128 crops are resized to it).
model = L(TestTimeWrapper)(model=_wrapper.model, input_size=[TEST_CROP, TEST_CROP])

dataloader.train.dataset.num_scenes = 400  # x 5 views: the physics generator's current scenes
for _mapper in (dataloader.train.mapper, dataloader.test.synthetic_test.mapper):
    _mapper.zoom_in = True
    _mapper.crop_size = CROP
dataloader.train.mapper.horizontal_flip = True

train.output_dir = "./output/synthetic_msmformer_rgbd_real_zoomin"
train.init_checkpoint = STAGE1_WEIGHTS  # the first stage it was trained from: stage 1
train.max_iter = ITERS
optimizer.lr = 3e-4
