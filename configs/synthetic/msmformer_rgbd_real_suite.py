"""Stage 2 of msm-segment's default first stage: the shipped stage-1 model
(configs/synthetic/msmformer_rgbd_real.py, msm_plugin/model_zoo/real_msmformer_rgbd_stage1.pth)
fine-tuned on the validation suite's scene and sensor distribution.

    python tools/train_net.py --config-file configs/synthetic/msmformer_rgbd_real_suite.py

One thing changes from stage 1: the training scenes. Stage 1 saw RealSense and Kinect v1 views
0.4-1.5 m away of the generator's default scenes; this stage sees ten recipes, one per kind of
rig of the validation suite (msm_plugin.scenegen.suite: the same cameras, view ranges,
arrangements, distractors and depth artefacts, other seeds, so no suite scene is trained on)
and stage 1's own distribution. The 16:9 cameras (RealSense at 1280 x 720, Azure Kinect) are
generated at 180 x 320 (scene and sensor: the fields of physics.SceneOptions and
SensorOptions, as dicts), the size msm-segment fits them to inside its 240 x 320 input
(TestTimeWrapper(keep_aspect=True)); a batch pads them at the bottom as msm-segment does.
Same architecture, mapper, optimizer and test-time pipeline as stage 1; bf16 autocast where
the CPU has native bf16 (train.amp="auto"; fp32 elsewhere). `--resume` continues an
interrupted run. Measured time and metrics: docs/RESULTS.md ("Training on the suite's
distribution").
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.data.datasets import concat_dataset_dicts
from msm_plugin.scenegen import synthetic_tabletop_dicts
from msm_plugin.scenegen.physics.sensor import EIGHT_BIT
from msm_plugin.scenegen.physics.source import DEFAULT_OBJECTS

from .msmformer_rgbd_real import HEIGHT, WIDTH, dataloader, lr_multiplier, model, optimizer, train

ITERS = 4000
SCENES = 48  # per recipe (x 5 views); stage 1's own distribution gets 2x
WIDE = int(round(WIDTH * 9 / 16))  # 180: a 16:9 frame fitted to the input's width

_VGA = dict(height=HEIGHT, width=WIDTH)
_HD = dict(height=WIDE, width=WIDTH)
_FLAT = ("book", "marker")  # no labelled paper: a sheet of paper is a distractor (background)


def _part(seed, camera, size, objects, scene=None, sensor=None, scenes=SCENES):
    return L(synthetic_tabletop_dicts)(split="train", num_scenes=scenes, seed=seed, generator="pybullet",
                                       camera=camera, objects=objects, scene=scene, sensor=sensor,
                                       num_workers=2, **size)


def training_parts(first_seed=5000):
    """The eleven parts, seeded first_seed (stage 1's distribution) to first_seed + 10 (one per
    suite rig; the suite itself is seeded 3001-3010)."""
    return [
        # stage 1's distribution: RealSense or Kinect v1, the generator's default scenes
        _part(first_seed, "mixed", _VGA, DEFAULT_OBJECTS, scenes=2 * SCENES),
        # close range over large objects, and close to straight down (a wrist camera)
        _part(first_seed + 1, "realsense", _VGA, (5, 9), dict(
            arrangements=("large",), distance_range=(0.35, 0.7), elevation_deg=(35, 60), flat_kinds=_FLAT)),
        _part(first_seed + 2, "realsense", _VGA, (4, 10), dict(
            arrangements=("row", "cluster", "scatter"), distance_range=(0.35, 0.7), elevation_deg=(30, 90),
            top_down_p=1 / 3, flat_kinds=_FLAT)),
        # far, every arrangement
        _part(first_seed + 3, "realsense", _VGA, (5, 15), dict(
            distance_range=(0.7, 1.5), elevation_deg=(20, 70), flat_kinds=_FLAT)),
        # 16:9 RealSense among a keyboard and paper
        _part(first_seed + 4, "realsense_hd", _HD, (5, 10), dict(
            arrangements=("cluster", "row"), distractors=("keyboard", "paper"), distance_range=(0.5, 1.0),
            elevation_deg=(30, 70), flat_kinds=_FLAT)),
        # Kinect v1: stacks and towers; a wall with fixtures beside the table
        _part(first_seed + 5, "kinect", _VGA, (3, 8), dict(
            arrangements=("tower", "stack"), distance_range=(0.8, 1.2), elevation_deg=(25, 60), flat_kinds=_FLAT)),
        _part(first_seed + 6, "kinect", _VGA, (4, 10), dict(
            arrangements=("row", "cluster"), distractors=("wall",), distance_range=(0.8, 1.2), elevation_deg=(20, 50),
            flat_kinds=_FLAT)),
        # Asus Xtion with boards and paper on the table
        _part(first_seed + 7, "xtion", _VGA, (4, 10), dict(
            arrangements=("row", "cluster"), distractors=("board", "paper"), distance_range=(0.8, 1.3),
            elevation_deg=(25, 65), flat_kinds=_FLAT)),
        # Azure Kinect (time of flight, 16:9) with a robot arm, a keyboard, a board and paper
        _part(first_seed + 8, "azure_kinect", _HD, (4, 10), dict(
            arrangements=("cluster", "tower", "scatter"), distractors=("arm", "keyboard", "board", "paper"),
            distance_range=(0.6, 1.2), elevation_deg=(30, 70), flat_kinds=_FLAT)),
        # depth artefacts: 8-bit depth; missing bands, large holes and a range cut-off
        _part(first_seed + 9, "realsense", _VGA, (4, 12), dict(distance_range=(0.6, 1.1), flat_kinds=_FLAT),
              dict(**EIGHT_BIT)),
        _part(first_seed + 10, "kinect", _VGA, (4, 12), dict(
            distance_range=(0.8, 1.2), elevation_deg=(25, 65), flat_kinds=_FLAT),
            dict(missing_bands=(1, 3), holes=(2, 6), max_range=1.4)),
    ]


dataloader.train.dataset = L(concat_dataset_dicts)(parts=training_parts())

train.output_dir = "./output/synthetic_msmformer_rgbd_real_suite"
train.init_checkpoint = "model_zoo://real_msmformer_rgbd_stage1.pth"  # stage 1, as shipped
train.max_iter = ITERS
train.amp = "auto"  # bf16 autocast where the CPU has native bf16 (AMX or AVX512-BF16), else fp32
