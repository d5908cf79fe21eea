"""UCN RGB-D (Xiang et al.): the ResNet34-8s embedding pair trained with the metric-learning
loss, clustered by vMF mean shift at test time. It is the paper's baseline and the way the
MSMFormer backbone is pre-trained (its backbone keys equal MSMFormer's `backbone.*`).

Published recipe: Adam, lr 1e-5, batch 16, 16 epochs of the Tabletop Object Dataset
(40k scenes x 5 object views / 16 = 200k iterations).
Test time: depth filter 0.5 on OCID (model.depth_filter_threshold=0.8 for OSD).
"""
import torch

from msm_plugin.config import LazyCall as L
from msm_plugin.modeling.ucn import UCN, EmbeddingLoss

from ..common.schedule import lr_multiplier
from ..common.train import train
from .data import dataloader
from .msmformer_rgbd import model as _msmformer

model = L(UCN)(
    # The very backbone of MSMFormer RGB-D, which UCN pre-trains.
    backbone=_msmformer.backbone,
    embedding_key="${.backbone.out_feature}",
    criterion=L(EmbeddingLoss)(alpha=0.02, delta=0.5, lambda_intra=10.0, lambda_inter=10.0),
    max_pixels_per_cluster=1000,
    kappa=20.0,
    num_seeds=100,
    max_iters=10,
    epsilon=0.04,
    depth_filter_threshold=0.5,
)

optimizer = L(torch.optim.Adam)(params=L("msm_plugin.solver.get_default_optimizer_params")(
    base_lr="${..lr}", weight_decay=0.0, weight_decay_norm=0.0, weight_decay_embed=0.0,
), lr=1e-5)

dataloader.train.total_batch_size = 16
train.max_iter = 200000
train.clip_grad.enabled = False
