"""Two-stage MSMFormer RGB-D: the first stage on the full image, then the zoom-in network on a
224 x 224 crop of each object (the "+ zoom-in" rows of the paper). Inference only.

Each stage loads its own checkpoint (ours, or the published ones):

    python tools/train_net.py --config-file configs/tabletop/msmformer_rgbd_refine.py --eval-only \
        model.first_stage.weights=first_stage.pth model.second_stage.weights=zoomin.pth

The evaluator reports the first-stage metrics ("uois") and the refined ones ("uois+").
For OSD use model.depth_filter_threshold=0.8.
"""
from msm_plugin.config import LazyCall as L

from .msmformer_rgbd import dataloader, lr_multiplier, optimizer, train
from .msmformer_rgbd import model as _first_stage_model
from .msmformer_rgbd_zoomin import model as _second_stage_model

model = L("msm_plugin.modeling.zoom_in.ZoomInRefiner")(
    first_stage=L("msm_plugin.checkpoint.pretrained.with_weights")(model=_first_stage_model, weights=""),
    second_stage=L("msm_plugin.checkpoint.pretrained.with_weights")(model=_second_stage_model, weights=""),
    crop_size=224,
    padding=0.25,
    overlap_threshold=0.5,
    depth_filter_threshold=0.5,  # OCID and the demo; 0.8 for OSD
    max_crops_per_batch=None,
)
