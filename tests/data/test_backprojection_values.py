"""Every depth -> XYZ back-projection (and the renderer's rays) with a camera whose fx != fy
and cx != cy, so that swapping either pair shows: x = (u - cx) z / fx, y = (v - cy) z / fy
for integer pixel (u, v) (column u, row v)."""
import json

import cv2
import numpy as np
import pytest

from msm_plugin.data import DatasetCatalog, RGBDDatasetMapper, register_coco_instances, register_ocid, register_osd, \
    register_tabletop
from msm_plugin.data import read_camera_json
from msm_plugin.scenegen import Camera, camera_rays, depth_to_pcd_xyz, generate_dataset, look_at
from msm_plugin.scenegen.raycast import render_view, sample_scene
from msm_plugin.scenegen.shading import normals_from_depth
from msm_plugin.scenegen.writers import COCO_JSON
from msm_plugin.data.transforms import depth_to_xyz
from msm_plugin.cli import segment as segment_cli
from helpers.tolerance import assert_close_scaled

H, W = 6, 9
CAMERA = {"fx": 50.0, "fy": 80.0, "cx": 3.5, "cy": 1.25}
RTOL = 1e-5  # float32 arithmetic, compared with float64


def _hand_xyz(depth_m, camera):
    """(H, W, 3) float64 by explicit loops."""
    h, w = depth_m.shape
    out = np.zeros((h, w, 3))
    for v in range(h):
        for u in range(w):
            z = float(depth_m[v, u])
            out[v, u] = ((u - camera["cx"]) * z / camera["fx"], (v - camera["cy"]) * z / camera["fy"], z)
    return out


def _depth_mm(h=H, w=W, seed=0):
    d = np.random.default_rng(seed).integers(400, 2000, size=(h, w)).astype(np.uint16)
    d[0, 0] = 0  # missing depth
    return d


def test_depth_to_xyz_on_hand_values():
    depth = _depth_mm() / 1000.0
    xyz = depth_to_xyz(depth, CAMERA)
    assert xyz.shape == (H, W, 3) and xyz.dtype == np.float32
    assert_close_scaled(xyz, _hand_xyz(depth, CAMERA), RTOL)
    # one pixel spelled out: (u, v) = (8, 5), z = 1 m
    one = depth_to_xyz(np.where(np.arange(H * W).reshape(H, W) == 5 * W + 8, 1.0, 0.0), CAMERA)
    assert_close_scaled(one[5, 8], [(8 - 3.5) / 50.0, (5 - 1.25) / 80.0, 1.0], RTOL)
    assert (one[0, 0] == 0).all()


def test_synthetic_pcd_points_on_hand_values():
    intr = Camera(fx=CAMERA["fx"], fy=CAMERA["fy"], cx=CAMERA["cx"], cy=CAMERA["cy"], height=H, width=W)
    depth_mm = _depth_mm(seed=1)
    xyz = depth_to_pcd_xyz(depth_mm, intr)
    expected = _hand_xyz(depth_mm / 1000.0, CAMERA)
    expected[depth_mm == 0] = np.nan
    assert_close_scaled(xyz, expected, RTOL)


def test_camera_rays_on_hand_values():
    intr = Camera(fx=CAMERA["fx"], fy=CAMERA["fy"], cx=CAMERA["cx"], cy=CAMERA["cy"], height=H, width=W)
    rays = camera_rays(intr)
    assert rays.shape == (H, W, 3)
    # a ray's parameter is depth: the ray is the back-projection at z = 1
    assert_close_scaled(rays, _hand_xyz(np.ones((H, W)), CAMERA), RTOL)


def _plane_depth(normal, offset, intr):
    """z of the camera-frame plane n . P = offset seen through each pixel."""
    rays = _hand_xyz(np.ones((intr.height, intr.width)), intr.as_dict())
    return (offset / (rays @ np.asarray(normal))).astype(np.float32)


def test_normals_from_depth_of_a_tilted_plane():
    intr = Camera(fx=60.0, fy=90.0, cx=7.5, cy=4.0, height=12, width=16)
    normal = np.array([0.3, -0.2, -1.0])
    normal /= np.linalg.norm(normal)  # faces the camera (negative z)
    depth = _plane_depth(normal, -1.0, intr)
    assert (depth > 0).all()
    n = normals_from_depth(depth, intr)
    # finite differences of a plane's depth: exact up to O(dz / f) (1.3e-3 here)
    assert_close_scaled(n, np.broadcast_to(normal, n.shape), 1e-2)
    swapped = Camera(fx=90.0, fy=60.0, cx=7.5, cy=4.0, height=12, width=16)
    assert np.abs(normals_from_depth(depth, swapped) - normal).max() > 5e-2  # 0.13: the check can fail


def test_rendered_table_back_projects_onto_the_table_plane():
    # the renderer casts rays through camera_rays; depth_to_xyz must invert them: the table
    # top is the world plane z = 0
    intr = Camera(fx=70.0, fy=110.0, cx=19.0, cy=10.0, height=24, width=32)
    scene = sample_scene(np.random.default_rng(1), num_objects=1)
    pose = look_at(np.array([0.05, -0.25, 0.45]), np.array([0.0, 0.02, 0.0]))  # tilted, close
    view = render_view(scene, intr, pose, objects=[], show_background=False)
    table = view.label == 2
    assert table.mean() > 0.95
    cam = depth_to_xyz(view.depth, intr.as_dict())[table]
    world = cam @ pose.rotation.T + pose.position
    assert_close_scaled(world[:, 2], np.zeros(len(world)), 1e-5)
    assert np.ptp(view.depth[table]) > 0.05  # the camera is tilted: depth varies across the view


def _write_png_pair(tmp_path, depth_mm):
    color = np.random.default_rng(0).integers(0, 255, size=depth_mm.shape + (3,), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "000000-color.png"), color)
    cv2.imwrite(str(tmp_path / "000000-depth.png"), depth_mm)
    return tmp_path / "000000-color.png", tmp_path / "000000-depth.png"


def test_demo_frame_xyz_on_hand_values(tmp_path):
    depth_mm = _depth_mm(seed=2)
    color, depth = _write_png_pair(tmp_path, depth_mm)
    # the authors' camera JSON names cx, cy x_offset, y_offset
    cam = tmp_path / "camera_params.json"
    cam.write_text(json.dumps({"fx": CAMERA["fx"], "fy": CAMERA["fy"], "x_offset": CAMERA["cx"],
                               "y_offset": CAMERA["cy"]}))
    camera = read_camera_json(str(cam))
    assert camera == CAMERA
    frame = segment_cli.load_frame(color=str(color), depth=str(depth), camera=camera)
    assert_close_scaled(frame.xyz, _hand_xyz(depth_mm / 1000.0, CAMERA), RTOL)


def test_mapper_xyz_from_a_depth_png_on_hand_values(tmp_path):
    depth_mm = _depth_mm(seed=3)
    color, depth = _write_png_pair(tmp_path, depth_mm)
    label = np.zeros(depth_mm.shape, np.uint8)
    label[2:5, 3:7] = 1
    cv2.imwrite(str(tmp_path / "label.png"), label)
    d = {"file_name": str(color), "depth_file_name": str(depth), "label_file_name": str(tmp_path / "label.png"),
         "camera": dict(CAMERA), "height": H, "width": W, "image_id": 0}
    out = RGBDDatasetMapper(is_train=False)(d)
    xyz = out["xyz"].numpy().transpose(1, 2, 0)
    assert_close_scaled(xyz, _hand_xyz(depth_mm / 1000.0, CAMERA), RTOL)


# generated sets in each layout with a non-square camera, through their loaders and the mapper
GEN = Camera(fx=52.0, fy=41.0, cx=33.5, cy=22.0, height=44, width=64)


def _register_fmt(fmt, root):
    name = f"t_bp_{fmt}"
    if fmt == "tod":
        register_tabletop(name, str(root), overwrite=True)
    elif fmt == "ocid":
        register_ocid(name, str(root), overwrite=True)
    elif fmt == "osd":
        register_osd(name, str(root), overwrite=True)
    else:
        register_coco_instances(name, {"thing_classes": ["object"]}, str(root / COCO_JSON.format(split="train")),
                                str(root), overwrite=True)
    return DatasetCatalog.get(name)


@pytest.mark.parametrize("fmt", ["tod", "ocid", "osd", "coco"])
def test_generated_sets_give_hand_xyz(tmp_path, fmt):
    generate_dataset(str(tmp_path), fmt=fmt, num_scenes=1, seed=3, intrinsics=GEN, degrade=False,
                     frames_per_sequence=1)
    d = _register_fmt(fmt, tmp_path)[0]
    if "camera" in d:
        assert d["camera"] == pytest.approx(GEN.as_dict())
    if fmt in ("ocid", "osd"):
        assert d.get("pcd_file_name")  # the mapper reads the point cloud the generator wrote
    depth_mm = cv2.imread(d["depth_file_name"], cv2.IMREAD_UNCHANGED)
    assert (depth_mm > 0).mean() > 0.5
    xyz = RGBDDatasetMapper(is_train=False)(d)["xyz"].numpy().transpose(1, 2, 0)
    assert_close_scaled(xyz, _hand_xyz(depth_mm / 1000.0, GEN.as_dict()), RTOL)
