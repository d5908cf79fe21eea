"""Stage 3 of msm-segment's zoom-in network: the zoom-in network of
configs/synthetic/msmformer_rgbd_real_zoomin_96.py (shipped as msm_plugin/model_zoo/real_msmformer_rgbd_zoomin_96.pth)
trained on at 96 x 96 on crops of the validation suite's distribution: the training parts of
configs/synthetic/msmformer_rgbd_real_suite.py (one per suite rig, other seeds, and the first
stage's own distribution; cached by that config's run).

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_zoomin_suite.py

One change from the shipped network's last stage: the scenes the crops are cut from. Same
crops (a square around one random object, padded by 0.05-0.5 of its side, at 96 x 96),
mirroring, colour jitter, optimizer; bf16 autocast where the CPU has native bf16.
Shipped as msm_plugin/model_zoo/real_msmformer_rgbd_zoomin.pth, with the stage-3 first stage
(configs/synthetic/msmformer_rgbd_real_suite_s3.py); with the stage-2 first stage it lowered
msm-segment on d435_close_topdown by 6.0 points of overlap F (docs/RESULTS.md, "Stage 3": the
run table, time and scores).
"""
from .msmformer_rgbd_real_suite import dataloader as _suite_loader
from .msmformer_rgbd_real_zoomin_96 import dataloader, lr_multiplier, model, optimizer, train

ITERS = 2500

dataloader.train.dataset = _suite_loader.train.dataset

train.output_dir = "./output/synthetic_msmformer_rgbd_real_zoomin_suite"
train.init_checkpoint = "model_zoo://real_msmformer_rgbd_zoomin_96.pth"  # the 96 x 96 stage, as shipped
train.max_iter = ITERS
train.amp = "auto"
