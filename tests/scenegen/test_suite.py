"""The validation suite's definition (msm_plugin.scenegen.suite): small sets that cover the
cameras, viewpoints, arrangements, distractors and artefacts the real rigs have, each cached
by a spec whose name changes with the generator. No scene is generated here."""
import dataclasses

import pytest

from msm_plugin.scenegen import SyntheticSetSpec
from msm_plugin.scenegen.cache import EXTRAS_VERSION, SIM_VERSION
from msm_plugin.scenegen.physics import CAMERAS, WIDE_CAMERAS, SceneOptions, SensorOptions
from msm_plugin.scenegen.suite import SUITE, select_sets
from msm_plugin.utils.errors import UserInputError


def _scene(s):
    return s.spec.scene or SceneOptions()


def _sensor(s):
    return s.spec.sensor or SensorOptions()


def test_small_named_sets_each_in_its_cameras_own_size():
    names = [s.name for s in SUITE]
    assert len(names) == len(set(names)) and 8 <= len(names) <= 12
    assert len({s.spec.cache_dir("/r") for s in SUITE}) == len(SUITE)  # each its own cache
    for s in SUITE:
        assert 8 <= s.num_views <= 12 and s.description and all(2 <= v <= 6 for v in s.views)
        assert s.spec.generator == "pybullet" and s.spec.split == "test"
        cam = CAMERAS[s.spec.camera].camera
        assert (s.spec.height, s.spec.width) == (cam.height, cam.width)  # the sensor's own image, not squeezed
        params = s.spec.params()
        assert params["sim_version"] == SIM_VERSION and params["extras_version"] == EXTRAS_VERSION


def test_the_suite_covers_the_rigs_of_the_issue():
    by_camera = {}
    for s in SUITE:
        by_camera.setdefault(s.spec.camera, []).append(s)
    assert {"realsense", "realsense_hd", "kinect", "xtion", "azure_kinect"} <= set(by_camera)
    close = [s for s in by_camera["realsense"] if _scene(s).distance_range[1] <= 0.7]
    assert close and min(_scene(s).distance_range[0] for s in close) == pytest.approx(0.35)
    assert any(_scene(s).elevation_deg == (30.0, 90.0) and _scene(s).top_down_p > 0 for s in close)  # straight down too
    assert any(_scene(s).distance_range == (0.7, 1.5) for s in by_camera["realsense"])  # far
    wide = [s for s in SUITE if s.spec.camera in WIDE_CAMERAS]
    assert {s.spec.camera for s in wide} == {"realsense_hd", "azure_kinect"}
    assert all(s.size == (720, 1280) for s in wide) and all(s.size == (480, 640) for s in by_camera["xtion"])
    arrangements = {a for s in SUITE for a in _scene(s).arrangements}
    assert {"tower", "stack", "row", "cluster", "large"} <= arrangements
    distractors = {d for s in SUITE for d in _scene(s).distractors}
    assert {"wall", "keyboard", "board", "paper", "arm"} <= distractors
    switches = [_sensor(s) for s in SUITE]
    assert any(o.quantize_step == pytest.approx(0.005) and o.max_range == pytest.approx(1.275) for o in switches)
    assert any(0 < o.max_range and o.quantize_step == 0 for o in switches)  # a range cut-off alone
    assert any(max(o.missing_bands) > 0 for o in switches) and any(max(o.holes) > 0 for o in switches)
    # paper is never a labelled object: the generator's own sheets are off in every set
    assert all(_scene(s).flat_kinds is not None and "paper" not in _scene(s).flat_kinds for s in SUITE)


def test_a_change_of_the_generator_or_the_set_renames_its_cache(monkeypatch):
    s = SUITE[0]
    before = s.spec.cache_dir("/r")
    assert dataclasses.replace(s.spec, seed=s.spec.seed + 1).cache_dir("/r") != before
    other = dataclasses.replace(s.spec, scene=dataclasses.replace(s.spec.scene, top_down_p=0.5))
    assert other.cache_dir("/r") != before
    import msm_plugin.scenegen.cache as cache

    monkeypatch.setattr(cache, "EXTRAS_VERSION", EXTRAS_VERSION + 1)
    assert s.spec.cache_dir("/r") != before
    # sets without the new options keep their names (and caches): no extras key
    plain = SyntheticSetSpec(num_scenes=2, generator="pybullet", camera="kinect")
    assert not {"scene", "sensor", "extras_version"} & set(plain.params())
    same = SyntheticSetSpec(num_scenes=2, generator="pybullet", camera="kinect", scene=SceneOptions(),
                            sensor=SensorOptions())
    assert same.cache_dir("/r") == plain.cache_dir("/r")


def test_bad_options_and_names_are_one_line_errors():
    with pytest.raises(UserInputError, match=r"unknown suite set 'nope'; the sets are d435_close_large, "):
        select_sets(["nope"])
    assert [s.name for s in select_sets(["kinect_wall", "d435_far"])] == ["d435_far", "kinect_wall"]  # suite order
    with pytest.raises(UserInputError, match=r"scene options: unknown distractor 'radiator'; expected some of wall, "):
        SceneOptions(distractors=("radiator",))
    with pytest.raises(UserInputError, match=r"unknown arrangement 'pile'"):
        SceneOptions(arrangements=("pile",))
    with pytest.raises(UserInputError, match=r"elevation_deg must be \(min, max\) with 0 <= min <= max <= 90"):
        SceneOptions(elevation_deg=(30, 120))
    with pytest.raises(UserInputError, match=r"top_down_p must be in \[0, 1\]"):
        SceneOptions(top_down_p=2)
    with pytest.raises(UserInputError, match=r"camera must be one of mixed, realsense, kinect, realsense_hd"):
        SyntheticSetSpec(num_scenes=1, generator="pybullet", camera="zed")
    with pytest.raises(UserInputError, match=r"scene and sensor are options of the pybullet generator"):
        SyntheticSetSpec(num_scenes=1, scene=SceneOptions(top_down_p=0.5))
    with pytest.raises(UserInputError, match=r"sensor must be a msm_plugin.scenegen.physics.SensorOptions"):
        SyntheticSetSpec(num_scenes=1, generator="pybullet", sensor={"max_range": 1.0})
