"""Synthetic scene generator: ray casting, z-buffer labels, determinism, layouts."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from msm_plugin.scenegen import generate_dataset, look_at, tabletop_camera
from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene
from msm_plugin.scenegen.raycast.primitives import INTERSECTORS, intersect_bowl, intersect_box, intersect_sphere
from msm_plugin.scenegen.source import LABEL_FIRST_OBJECT
from helpers.file_tree import tree_digest

REPO = Path(__file__).resolve().parents[2]


def _ray(d):
    return np.asarray([d], dtype=np.float32)


def test_primitive_hits_known_distances():
    o = [0.0, 0.0, 5.0]
    down = _ray([0, 0, -1])
    assert intersect_box(o, down)[0] == pytest.approx(4.0)
    assert intersect_sphere(o, down)[0] == pytest.approx(4.0)
    for fam in ("cylinder", "cone", "ellipsoid", "box"):
        assert np.isfinite(INTERSECTORS[fam](o, down)[0])
        assert np.isinf(INTERSECTORS[fam](o, _ray([0, 0, 1]))[0])  # pointing away
    assert np.isinf(intersect_sphere(o, _ray([1, 0, 0]))[0])


def test_bowl_is_concave():
    # Straight down through the opening: the inner surface at depth `inner` below the rim.
    assert intersect_bowl([0.0, 0.0, 5.0], _ray([0, 0, -1]), 0.8)[0] == pytest.approx(5.8)
    # From below: the outer surface.
    assert intersect_bowl([0.0, 0.0, -5.0], _ray([0, 0, 1]), 0.8)[0] == pytest.approx(4.0)
    # Onto the rim ring from above.
    assert intersect_bowl([0.9, 0.0, 5.0], _ray([0, 0, -1]), 0.8)[0] == pytest.approx(5.0)


def test_scene_is_deterministic_and_populated():
    a, b = sample_scene(np.random.default_rng(3)), sample_scene(np.random.default_rng(3))
    assert a.describe() == b.describe()
    sizes = [len(sample_scene(np.random.default_rng(s)).objects) for s in range(30)]
    assert 1 <= min(sizes) and max(sizes) <= 20 and max(sizes) > 5


def test_render_depth_labels_and_occlusion():
    intr = tabletop_camera(height=60, width=80)
    scene = sample_scene(np.random.default_rng(0), num_objects=6)
    pose = look_at(np.array([0.0, -0.01, 1.0]) + scene.focus, scene.focus)
    view = render_view(scene, intr, pose)
    table_only = render_view(scene, intr, pose, objects=[])
    obj = view.label >= LABEL_FIRST_OBJECT
    assert obj.any()
    # Objects stand on the table: wherever one is seen, it is nearer than the table behind it.
    behind = table_only.depth[obj]
    assert np.all(view.depth[obj][behind > 0] < behind[behind > 0] + 1e-4)
    assert set(np.unique(table_only.label)) <= {0, 1, 2}
    assert view.depth_mm.dtype == np.uint16
    # millimetre rounding (an absolute 0.5 mm) plus float32 rounding of the depth's magnitude
    np.testing.assert_allclose(view.depth_mm / 1000.0, view.depth, rtol=0,
                               atol=5e-4 + 1e-6 * max(1.0, float(view.depth.max())))


def test_render_table_plane_depth_is_exact():
    intr = tabletop_camera(height=48, width=64)
    scene = sample_scene(np.random.default_rng(1), num_objects=1)
    pose = look_at(np.array([0.0, 0.0, 0.8]), np.array([0.0, 1e-3, 0.0]))  # straight down, 0.8 m
    v = render_view(scene, intr, pose, objects=[], show_background=False)
    assert v.label[24, 32] == 2 and v.depth[24, 32] == pytest.approx(0.8, rel=1e-5)


def test_depth_degradation_adds_holes_and_noise():
    intr = tabletop_camera(height=60, width=80)
    scene = sample_scene(np.random.default_rng(5))
    pose = sample_pose(np.random.default_rng(5), scene.focus, azimuth=scene.azimuth)
    clean = render_view(scene, intr, pose)
    noisy = render_view(scene, intr, pose, degrade=True, rng=np.random.default_rng(0))
    assert (noisy.depth == 0).sum() > (clean.depth == 0).sum()
    both = (noisy.depth > 0) & (clean.depth > 0)
    assert 0 < np.abs(noisy.depth[both] - clean.depth[both]).mean() < 0.02
    np.testing.assert_array_equal(noisy.label, clean.label)


def test_intrinsics_scale_with_size():
    i = tabletop_camera(height=120, width=160)
    assert (i.fx, i.fy, i.cx, i.cy) == pytest.approx((579.411 / 4, 579.411 / 4, 80.0, 60.0))


@pytest.mark.parametrize("fmt", ["tod", "ocid", "osd", "coco"])
def test_generator_output_is_a_function_of_the_seed(tmp_path, fmt):
    kw = dict(fmt=fmt, num_scenes=2, height=30, width=40)
    generate_dataset(str(tmp_path / "a"), seed=7, **kw)
    generate_dataset(str(tmp_path / "b"), seed=7, **kw)
    generate_dataset(str(tmp_path / "c"), seed=8, **kw)
    assert tree_digest(tmp_path / "a") == tree_digest(tmp_path / "b")
    assert tree_digest(tmp_path / "a") != tree_digest(tmp_path / "c")


def test_tod_layout_has_seven_views(tmp_path):
    generate_dataset(str(tmp_path), fmt="tod", num_scenes=1, height=30, width=40)
    scene = tmp_path / "training_set" / "scene_00000"
    names = sorted(p.name for p in scene.iterdir())
    for v in range(7):
        assert {f"rgb_{v:05d}.jpeg", f"depth_{v:05d}.png", f"segmentation_{v:05d}.png"} <= set(names)
    assert "scene_description.txt" in names
    from msm_plugin.data.io import read_label

    assert set(np.unique(read_label(str(scene / "segmentation_00000.png")))) == {0}  # background only
    assert set(np.unique(read_label(str(scene / "segmentation_00001.png")))) <= {0, 1}  # table only


def test_cli(tmp_path):
    out = tmp_path / "osd"
    r = subprocess.run([sys.executable, str(REPO / "tools" / "make_synthetic_tabletop.py"), "--out", str(out),
                        "--format", "osd", "--scenes", "2", "--seed", "1", "--height", "24", "--width", "32"],
                       capture_output=True, text=True, cwd=str(REPO), timeout=120,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "image_color").iterdir()) == ["learn0.png", "test0.png"]


def test_cli_reports_a_bad_camera_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "tools" / "make_synthetic_tabletop.py"), "--out", str(tmp_path),
                        "--format", "tod", "--scenes", "1", "--height", "24", "--width", "32", "--fy", "-5"],
                       capture_output=True, text=True, cwd=str(REPO), timeout=120,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == ("make_synthetic_tabletop: error: --fx/--fy/--cx/--cy: camera fy = -5.0 must be a "
                                "focal length in pixels, > 0")
