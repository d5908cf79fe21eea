"""The published MSMFormer RGB-D (configs/tabletop/msmformer_rgbd.py: model, AdamW at 1e-4 with
0.1x backbone lr, clipping at 0.01, batch 4, 71,000 iterations) trained on the synthetic
tabletop scenes at the Tabletop camera's 480 x 640, as the main job's two stages (GPU-sized):

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_full.py --num-gpus N

Stage 1 pre-trains the backbone with UCN's published recipe (configs/synthetic/ucn_rgbd.py:
Adam at 1e-5, batch 16, 200,000 iterations); stage 2 trains the whole model from it. The
data: 40,000 training scenes x 5 object views (seed 0), no augmentation, and a held-out test
set of 20 scenes x 5 views (seed 1000) at the training set's size and camera. The learning
rate decays by a cosine after a 2 % warmup, as in the main job.

configs/synthetic/msmformer_rgbd.py (the CPU main job) is this config made smaller.
"""
import os

from fvcore.common.param_scheduler import CosineParamScheduler

from msm_plugin.config import LazyCall as L
from msm_plugin.scenegen import synthetic_tabletop_dicts

from ..tabletop.msmformer_rgbd import dataloader, lr_multiplier, model, optimizer, train

dataloader.train.dataset = L(synthetic_tabletop_dicts)(
    split="train", num_scenes=40000, seed=0, height=480, width=640, focal_scale=1.0
)
dataloader.train.mapper.chromatic_jitter = False
dataloader.train.mapper.depth_gamma_noise = False
dataloader.train.mapper.ellipse_dropout = False
dataloader.train.mapper.gp_noise = False
dataloader.train.num_workers = 1
dataloader.test = {
    "synthetic_test": L("msm_plugin.data.build_test_loader")(
        # the training set's image size and camera, another seed
        dataset=L(synthetic_tabletop_dicts)(
            split="test", num_scenes=20, seed=1000, height="${dataloader.train.dataset.height}",
            width="${dataloader.train.dataset.width}", focal_scale="${dataloader.train.dataset.focal_scale}",
        ),
        mapper=L("msm_plugin.registry.build_dataset_mapper")(name="RGBDDatasetMapper", is_train=False),
    )
}
dataloader.evaluator = L("msm_plugin.registry.build_evaluator")(
    name="UOISEvaluator", dataset_name="synthetic_test", output_dir="${train.output_dir}",
    overlay_dir="${train.output_dir}/overlays", num_overlays=8,
)

lr_multiplier.scheduler = L(CosineParamScheduler)(start_value=1.0, end_value=0.02)
lr_multiplier.warmup_length = 0.02

train.output_dir = "./output/synthetic_msmformer_rgbd_full"
# Stage 1, run first by tools/train_net.py into <output_dir>/pretrain (skipped when its
# model_final.pth exists; --resume resumes it): UCN's metric-learning loss trains the
# embedding backbone alone, then stage 2 trains the whole model from it. With the same
# backbone and data (train_net.py hands stage 2's model.backbone and dataloader.train over).
train.pretrain = dict(
    config_file=os.path.join(os.path.dirname(__file__), "ucn_rgbd.py"),
    max_iter=200000,
    overrides=["optimizer.lr=1e-5", "dataloader.train.total_batch_size=16"],
    output_dir="",  # "": <train.output_dir>/pretrain
)
train.eval_period = 0  # evaluated once, at the end

# msm-segment resizes frames to the training size (XYZ is metric, so it stays valid).
demo = dict(input_size=[480, 640])
