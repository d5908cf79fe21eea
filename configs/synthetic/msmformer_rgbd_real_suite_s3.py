"""Stage 3 of msm-segment's default first stage: stage 2 (configs/synthetic/msmformer_rgbd_real_suite.py)
trained on, from its shipped weights, on fresh scenes of the same eleven recipes.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_suite_s3.py

One thing changes from stage 2: the scenes are new ones (seeds 6000-6010 instead of 5000-5010;
the validation suite's are 3001-3010), so that the network sees twice as many views of the
suite's distribution in all, not the same 2,400 again. Same recipes, model, optimiser and
schedule (3,000 iterations instead of 4,000, to fit one session); bf16 autocast where the CPU
has native bf16. `--resume` continues an interrupted run. Shipped as
msm_plugin/model_zoo/real_msmformer_rgbd.pth (with the zoom-in network of
configs/synthetic/msmformer_rgbd_real_zoomin_suite.py); it starts from stage 2's weights,
shipped as real_msmformer_rgbd_stage2.pth. Measured time and metrics: docs/RESULTS.md
("Stage 3", run table).
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.data.datasets import concat_dataset_dicts

from .msmformer_rgbd_real_suite import dataloader, lr_multiplier, model, optimizer, train, training_parts

ITERS = 3000

dataloader.train.dataset = L(concat_dataset_dicts)(parts=training_parts(first_seed=6000))

train.output_dir = "./output/synthetic_msmformer_rgbd_real_suite_s3"
train.init_checkpoint = "model_zoo://real_msmformer_rgbd_stage2.pth"  # stage 2, as shipped
train.max_iter = ITERS
train.amp = "auto"
