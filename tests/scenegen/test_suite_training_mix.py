"""The suite-distribution training config (configs/synthetic/msmformer_rgbd_real_suite.py)
and what it is built from: concat_dataset_dicts, scene / sensor options given as dicts.
No physics scene is generated here; the parts' specs are checked as the generator would."""
import os

import pytest

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.data.datasets import concat_dataset_dicts
from msm_plugin.scenegen import SyntheticSetSpec
from msm_plugin.scenegen.datasets import _options
from msm_plugin.scenegen.physics import CAMERAS, SceneOptions, SensorOptions
from msm_plugin.scenegen.suite import SUITE
from msm_plugin.utils.errors import UserInputError

CONFIG = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "synthetic", "msmformer_rgbd_real_suite.py")


def test_concat_renumbers_image_ids_and_names_the_part():
    a = [{"file_name": "a0", "image_id": 0}, {"file_name": "a1", "image_id": 1}]
    b = [{"file_name": "b0", "image_id": 0}]
    out = concat_dataset_dicts([a, b])
    assert [d["file_name"] for d in out] == ["a0", "a1", "b0"]
    assert [d["image_id"] for d in out] == [0, 1, 2]
    assert [d["dataset_part"] for d in out] == [0, 0, 1]
    assert b[0]["image_id"] == 0 and "dataset_part" not in b[0]  # the parts are not changed


@pytest.mark.parametrize("parts, expected", [
    ({"a": []}, "list of lists"),
    ([[{"file_name": "x"}], []], "part 1 is empty"),
    ([[{"file_name": "x"}], "abc"], "part 1 must be a list"),
    ([[3]], "holds a int"),
])
def test_concat_names_a_bad_part(parts, expected):
    with pytest.raises(UserInputError, match=expected):
        concat_dataset_dicts(parts)


def test_scene_and_sensor_dicts_become_the_generators_options():
    spec = _options(dict(scene={"arrangements": ["row"], "distance_range": [0.4, 0.8]},
                         sensor={"missing_bands": [1, 3], "max_range": 1.4}))
    assert spec["scene"] == SceneOptions(arrangements=("row",), distance_range=(0.4, 0.8))
    assert spec["sensor"] == SensorOptions(missing_bands=(1, 3), max_range=1.4)
    # the same set whether its options come as objects or as a config's dicts: one cache
    kw = dict(num_scenes=2, generator="pybullet", camera="kinect", height=240, width=320)
    as_dicts = SyntheticSetSpec(**_options(dict(kw, scene={"arrangements": ["row"]}, sensor={"max_range": 1.4})))
    as_objects = SyntheticSetSpec(**kw, scene=SceneOptions(arrangements=("row",)), sensor=SensorOptions(max_range=1.4))
    assert as_dicts.cache_dir("/r") == as_objects.cache_dir("/r")
    with pytest.raises(UserInputError, match="unknown scene option 'distance'"):
        _options(dict(scene={"distance": (0.4, 0.8)}))


def _parts():
    cfg = LazyConfig.load(CONFIG)
    parts = cfg.dataloader.train.dataset.parts
    specs = []
    for p in parts:
        kw = {k: v for k, v in p.items() if k not in ("_target_", "num_workers")}
        kw = instantiate(kw)  # the config's lists and dicts as plain values
        specs.append(SyntheticSetSpec(**_options(kw)))
    return cfg, specs


def test_the_training_mix_covers_every_suite_rig_with_other_seeds():
    cfg, specs = _parts()
    assert cfg.train.init_checkpoint.endswith("real_msmformer_rgbd_stage1.pth") and cfg.train.amp == "auto"
    suite_seeds = {s.spec.seed for s in SUITE}
    suite_dirs = {s.spec.cache_dir("/r") for s in SUITE}
    assert all(s.split == "train" and s.seed not in suite_seeds for s in specs)
    assert not suite_dirs & {s.cache_dir("/r") for s in specs}  # no suite scene is trained on
    assert len({s.cache_dir("/r") for s in specs}) == len(specs)
    cameras = {s.camera for s in specs}
    assert {s.spec.camera for s in SUITE} <= cameras and "mixed" in cameras
    for s in specs:
        cam = CAMERAS.get(s.camera)
        if cam is not None and cam.camera.width * 9 == cam.camera.height * 16:  # 16:9: fitted to the input's width
            assert (s.height, s.width) == (180, 320)
        else:
            assert (s.height, s.width) == (240, 320)
    # each artefact and each distractor of the suite is in some training part
    sensors = [s.sensor or SensorOptions() for s in specs]
    assert any(o.quantize_step > 0 for o in sensors) and any(o.missing_bands[1] > 0 for o in sensors)
    assert any(o.holes[1] > 0 for o in sensors) and any(o.max_range > 0 for o in sensors)
    distractors = {d for s in specs for d in (s.scene or SceneOptions()).distractors}
    assert distractors == {d for s in SUITE for d in (s.spec.scene or SceneOptions()).distractors}
