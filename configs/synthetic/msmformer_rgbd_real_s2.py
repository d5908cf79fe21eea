"""Stage 2 of msm-segment's default model: the stage-1 real-frames model
(configs/synthetic/msmformer_rgbd_real.py) fine-tuned further on the physics generator's
current scenes (rows, touching clusters, stacks, leaning and flat objects, up to 20 objects:
docs/DATA.md), with the published depth augmentations, scale jitter and mirroring.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real.py      # stage 1
    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_s2.py   # stage 2

Stage 2 starts from stage 1's model_final.pth (``train.init_checkpoint``; ``--weights FILE``
starts it from another checkpoint, e.g. the shipped stage-1 weights msm_plugin/model_zoo/real_msmformer_rgbd_stage1.pth
to continue the shipped model). Same architecture and test-time pipeline as stage 1. Measured
time and metrics: docs/RESULTS.md.
"""
from .msmformer_rgbd_real import HEIGHT, WIDTH, dataloader, lr_multiplier, model, optimizer, train

ITERS = 1100

dataloader.train.dataset.num_scenes = 400  # x 5 views
# The published augmentations (UOIS-Net / MSMFormer mapper): depth gamma noise, smooth XYZ
# noise and ellipse holes on top of the sensor model, colour jitter (stage 1 has it already).
dataloader.train.mapper.depth_gamma_noise = True
dataloader.train.mapper.gp_noise = True
dataloader.train.mapper.ellipse_dropout = True
# Scale jitter: a window of 0.6-1.0 of the view resized to 0.8 x the view, so objects come out
# 0.8-1.33x their rendered size (real objects are often closer than the generator's cameras
# put them), and the iterations cost 0.64x the full view's. Mirroring doubles the layouts.
dataloader.train.mapper.scale_jitter = (0.6, 1.0)
dataloader.train.mapper.scale_jitter_size = (int(0.8 * HEIGHT), int(0.8 * WIDTH))
dataloader.train.mapper.horizontal_flip = True

train.output_dir = "./output/synthetic_msmformer_rgbd_real_s2"
train.init_checkpoint = "./output/synthetic_msmformer_rgbd_real/model_final.pth"
train.max_iter = ITERS
optimizer.lr = 2e-4  # a second fine-tuning stage: below stage 1's 3e-4
