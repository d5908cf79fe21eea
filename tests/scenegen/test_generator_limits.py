"""The generators' limits, one rule for both sources: at most MAX_OBJECTS objects a scene,
a seed >= 0, images within the readers' size limit, intrinsics the dataset checks accept,
and at most MAX_FRAMES_PER_SEQUENCE OCID frames; each refused before anything is written."""
import warnings

import pytest

from msm_plugin.scenegen import (MAX_FRAMES_PER_SEQUENCE, MAX_OBJECTS, Camera, SyntheticSetSpec, check_objects,
                                 generate_dataset, make_source)
from msm_plugin.scenegen.physics import PhysicsSource
from msm_plugin.structures import CameraError
from msm_plugin.utils.errors import UserInputError


def test_the_object_count_is_bounded_for_the_physics_generator_and_its_sets():
    assert check_objects((1, MAX_OBJECTS)) == (1, MAX_OBJECTS)
    with pytest.raises(UserInputError, match=rf"objects 2000 2000: a scene holds at most {MAX_OBJECTS} objects"):
        PhysicsSource(objects=(2000, 2000))  # each object was minutes of simulation, with no bound
    with pytest.raises(UserInputError, match=rf"at most {MAX_OBJECTS} objects"):
        make_source("pybullet", objects=(1, MAX_OBJECTS + 1))
    with pytest.raises(UserInputError, match=rf"at most {MAX_OBJECTS} objects"):
        SyntheticSetSpec(num_scenes=1, generator="pybullet", objects=(1, 100))


def test_a_raycast_set_refuses_the_physics_options_it_would_ignore():
    with pytest.raises(UserInputError, match=r"objects=\(1, 5\) and camera='mixed' are options of the pybullet "
                                             r"generator; the raycast generator draws 1-20"):
        SyntheticSetSpec(num_scenes=1, objects=(1, 5))
    SyntheticSetSpec(num_scenes=1, objects=(1, 20), camera="mixed")  # the defaults, spelt out


def test_a_negative_seed_is_refused(tmp_path):
    with pytest.raises(UserInputError, match=r"seed must be >= 0, got -1"):
        SyntheticSetSpec(num_scenes=1, seed=-1)
    with pytest.raises(UserInputError, match=r"seed must be >= 0 .*got -1"):
        generate_dataset(str(tmp_path / "out"), fmt="tod", num_scenes=1, seed=-1, height=16, width=16)
    assert not (tmp_path / "out").exists()


def test_images_beyond_the_readers_size_limit_are_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MSM_MAX_IMAGE_PIXELS", "200")
    with pytest.raises(UserInputError, match=r"16 x 16 images are 256 pixels, more than the limit of 200 "
                                             r"\(MSM_MAX_IMAGE_PIXELS\)"):
        generate_dataset(str(tmp_path / "out"), fmt="tod", num_scenes=1, height=16, width=16)
    assert not (tmp_path / "out").exists()


def test_intrinsics_are_checked_as_the_dataset_checks_check_them(tmp_path):
    """fx 1e9 (a 0-degree field of view) was written, then refused by check_dataset."""
    far = Camera(1e9, 1e9, 8.0, 8.0, 16, 16)
    with pytest.raises(CameraError, match=r"intrinsics: camera fx = 1e\+09 gives a 0\.0 degree"):
        generate_dataset(str(tmp_path / "out"), fmt="tod", num_scenes=1, intrinsics=far)
    with pytest.raises(CameraError, match=r"focal_scale: camera fx = .* degree"):  # each camera model, zoomed
        generate_dataset(str(tmp_path / "out"), fmt="tod", num_scenes=1, height=16, width=16, generator="pybullet",
                         generator_options={"focal_scale": 1e9})
    assert not (tmp_path / "out").exists()


def test_frames_per_sequence_is_bounded(tmp_path):
    with pytest.raises(UserInputError, match=rf"frames_per_sequence must be in 1-{MAX_FRAMES_PER_SEQUENCE}"):
        generate_dataset(str(tmp_path / "out"), fmt="ocid", num_scenes=1, height=16, width=16,
                         frames_per_sequence=MAX_FRAMES_PER_SEQUENCE + 1)
    assert not (tmp_path / "out").exists()


def test_a_layout_cap_below_the_objects_asked_for_warns(tmp_path):
    """OCID scenes hold at most 12 objects: objects (1, 20) says it is drawn as 1-12."""
    (tmp_path / "a_file").write_text("x")  # the run stops after the warning, before pybullet starts
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(UserInputError, match="is a file"):
            generate_dataset(str(tmp_path / "a_file"), fmt="ocid", num_scenes=1, height=16, width=16,
                             generator="pybullet", generator_options={"objects": (1, 20)})
    messages = [str(w.message) for w in caught]
    assert messages == ["ocid scenes hold at most 12 objects, as the real OCID frames: objects 1-20 are drawn as "
                        "1-12 per scene"], messages
