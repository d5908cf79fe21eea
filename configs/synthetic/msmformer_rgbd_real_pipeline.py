"""msm-segment's whole pipeline for real camera frames, as one model: the real-frames MSMFormer
(configs/synthetic/msmformer_rgbd_real.py, trained in three stages: the last is
configs/synthetic/msmformer_rgbd_real_suite_s3.py) on the frame at 240 x 320, its zoom-in
network (configs/synthetic/msmformer_rgbd_real_zoomin_96.py, then
configs/synthetic/msmformer_rgbd_real_zoomin_suite.py) on a 96 x 96 crop of each object it
finds, then the edge and table refiners at the frame's own resolution. Inference only: the two
networks are trained by their own configs.

Each network loads its own weights (``with_weights``): the shipped ones by default
(``model_zoo://NAME`` is msm_plugin/model_zoo/NAME), so it needs no --weights:

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_pipeline.py --eval-only

and with networks of your own:

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_pipeline.py --eval-only \\
        model.model.first_stage.weights=output/synthetic_msmformer_rgbd_real_suite_s3/model_final.pth \\
        model.model.second_stage.weights=output/synthetic_msmformer_rgbd_real_zoomin_suite/model_final.pth

The evaluator scores the first stage's own masks as "uois" and the pipeline's as "uois+".
msm_plugin/model_zoo/real_msmformer_rgbd.yaml is this config's ``model`` (model_zoo.export_config),
so msm-segment, the ROS node, tools/export_onnx.py and --eval-only run the same pipeline.
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.modeling.zoom_in import ZoomInRefiner

from .msmformer_rgbd_real import dataloader, lr_multiplier, optimizer, train
from .msmformer_rgbd_real import model as _real
from .msmformer_rgbd_real_zoomin import TEST_CROP
from .msmformer_rgbd_real_zoomin import model as _zoom_in

_WITH_WEIGHTS = "msm_plugin.checkpoint.pretrained.with_weights"

model = _real  # the TestTimeWrapper: input size and refiners as the real-frames config sets them
model.model = L(ZoomInRefiner)(
    first_stage=L(_WITH_WEIGHTS)(model=_real.model, weights="model_zoo://real_msmformer_rgbd.pth"),
    second_stage=L(_WITH_WEIGHTS)(model=_zoom_in.model, weights="model_zoo://real_msmformer_rgbd_zoomin.pth"),
    crop_size=TEST_CROP,  # the size the zoom-in network was trained at last
    # an object whose crop keeps no instance keeps its first-stage mask where no refined mask
    # claims it: an empty or mis-segmented crop is no evidence that the object is absent
    keep_unrefined=True,
    # a crop instance at least 30 % inside its object's mask and otherwise on uncovered pixels is
    # kept: the rest of an object the first stage joined, in part, to a neighbour's mask
    min_inside=0.3,
    # an object the depth filter takes out (valid depth on under half its pixels: nearer than the
    # sensor's minimum range, black or glossy) keeps its first-stage mask, uncropped, where no
    # refined mask claims it; the table refiner's depthless_fraction then keeps it too
    keep_without_depth=True,
)
train.output_dir = "./output/synthetic_msmformer_rgbd_real_pipeline"
train.init_checkpoint = ""  # each network names its own weights above
