"""The default model of msm-segment: MSMFormer RGB-D for real camera frames, trained on the
physics scenes (msm_plugin.scenegen.physics: YCB meshes, primitives and random meshes dropped with
pybullet, RealSense / Kinect cameras, a depth-sensor model) at 240 x 320, on a CPU.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real.py

It fine-tunes the main job's model (configs/synthetic/msmformer_rgbd.py, shipped as
msm_plugin/model_zoo/synthetic_msmformer_rgbd.pth; the main job's command reproduces it)
on the physics scenes: same architecture, 2.5x the input size. The training and the held-out
test sets are generated on first use and cached under $MSM_DATASETS/synthetic_tabletop/.
`--resume` continues an interrupted run. Measured time and metrics: docs/RESULTS.md.

At test time the frame is segmented at 240 x 320 and its masks are refined with the table
plane at the frame's own resolution (the model is a TestTimeWrapper around the MSMFormer;
msm_plugin.modeling.test_time.TableRefiner): the model decides which pixels form which
object, the depth decides where an object ends. msm-segment writes the refined masks, and
`--eval-only` scores them as "uois+" (the MSMFormer's own as "uois"):

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real.py --eval-only \
        --weights msm_plugin/model_zoo/real_msmformer_rgbd_stage1.pth

Training trains the wrapped MSMFormer (its checkpoints have the MSMFormer's tensor names).
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.scenegen import synthetic_tabletop_dicts
from msm_plugin.model_zoo import MAIN_JOB_WEIGHTS
from msm_plugin.modeling.test_time import EdgeRefiner, TableRefiner, TestTimeWrapper

from .msmformer_rgbd import dataloader, lr_multiplier, optimizer, train
from .msmformer_rgbd import model as _msmformer

HEIGHT, WIDTH = 240, 320
TRAIN_SCENES, TEST_SCENES = 320, 20  # x 5 views each
ITERS = 1600

_SCENES = dict(generator="pybullet", height=HEIGHT, width=WIDTH, num_workers=2)
dataloader.train.dataset = L(synthetic_tabletop_dicts)(split="train", num_scenes=TRAIN_SCENES, seed=0, **_SCENES)
dataloader.test.synthetic_test.dataset = L(synthetic_tabletop_dicts)(
    split="test", num_scenes=TEST_SCENES, seed=1000, **_SCENES
)
dataloader.evaluator.dataset_name = "synthetic_test"
# The sensor model already puts real holes, flying pixels and noise into the depth; the
# rendered colours are flat, so colour jitter keeps the model from trusting them.
dataloader.train.mapper.chromatic_jitter = True

train.output_dir = "./output/synthetic_msmformer_rgbd_real"
train.pretrain = None
train.init_checkpoint = MAIN_JOB_WEIGHTS
train.max_iter = ITERS
# fp32, not the main job's "auto": train.amp=auto makes a step 1.8x cheaper on a CPU with
# native bf16 (bench/bench_train.py), but its cost in accuracy on this config is not measured
train.amp = "fp32"
train.checkpointer = dict(period=100, max_to_keep=2)
optimizer.lr = 3e-4  # fine-tuning: 1e-3 is the main job's rate from random weights

# At test time: the frame at the training size; the model's outlines snapped to the frame's
# colour and depth edges (EdgeRefiner: its masks come from a 60 x 80 grid), then refined with
# the table plane at full resolution, then snapped again within 2 pixels (msm-segment
# --no-table-refine keeps the model's own masks). Physical settings (1 cm over the table,
# 1.5 cm between neighbouring points), not tuned on any frame; docs/RESULTS.md measures each stage.
model = L(TestTimeWrapper)(
    model=_msmformer,
    input_size=[HEIGHT, WIDTH],
    # keep_beyond_hull: a mask the plane would drop that stands above it beyond the table's
    # visible hull (on a large box, the table's top hidden under it) keeps its learned mask;
    # chosen with the stage-2 network on the validation suite (docs/RESULTS.md). depthless_fraction:
    # a mask with valid depth on under half its pixels (nearer than the sensor's minimum range,
    # black or glossy) keeps its learned mask, the depth being no evidence against it. facing_angle:
    # the table's top leaves out the plane's inliers facing more than 60 degrees away (the band
    # where a wall crosses the table's height, which stretched the hull over the wall).
    # max_added_height: nothing taller than 30 cm (a robot arm) is added from depth alone;
    # depthless_support: a kept mask mostly without depth whose depth is support keeps its whole
    # mask; partial_takes: a component no mask covers a fair share of, or taller than 30 cm, goes
    # to no mask whole; min_enclosure 0.4: a bottle against a box is not joined into it
    table_refiner=L(TableRefiner)(min_support=0.3, min_share=0.2, keep_beyond_hull=True, depthless_fraction=0.5,
                                  facing_angle=60.0, max_added_height=0.3, depthless_support=0.5,
                                  partial_takes=True, min_enclosure=0.4),
    edge_refiner=L(EdgeRefiner)(),
    final_edge_refiner=L(EdgeRefiner)(band=2, radius=9, step=3),
)
