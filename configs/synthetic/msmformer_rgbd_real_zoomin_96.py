"""Stage 2 of msm-segment's zoom-in network: the stage-1 zoom-in network
(configs/synthetic/msmformer_rgbd_real_zoomin.py, 128 x 128 crops) trained on at 96 x 96, the
crop size msm-segment runs it at.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_zoomin.py      # stage 1
    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_zoomin_96.py   # stage 2

Stage 2 starts from stage 1's model_final.pth (``train.init_checkpoint``; ``--weights FILE``
starts it from another checkpoint, e.g. the shipped msm_plugin/model_zoo/real_msmformer_rgbd_zoomin_96.pth
to train the shipped network on). The crops are made as in stage 1 (a square around one random
object, padded by 0.05-0.5 of its side), resized to 96 x 96 instead of 128 x 128: the network
then sees at training the object sizes in pixels that it gets at test time, and an iteration
costs about 0.56x stage 1's. Measured time and metrics: docs/RESULTS.md.
"""
from .msmformer_rgbd_real_zoomin import TEST_CROP, dataloader, lr_multiplier, model, optimizer, train

ITERS = 3000

for _mapper in (dataloader.train.mapper, dataloader.test.synthetic_test.mapper):
    _mapper.crop_size = TEST_CROP  # 96, a multiple of the model's size divisibility (32)

train.output_dir = "./output/synthetic_msmformer_rgbd_real_zoomin_96"
train.init_checkpoint = "./output/synthetic_msmformer_rgbd_real_zoomin/model_final.pth"
train.max_iter = ITERS
optimizer.lr = 2e-4  # a second stage: below stage 1's 3e-4
