"""Generated fixtures in each layout, loaded back through the registered datasets."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from msm_plugin.data import (DataFileError, DatasetCatalog, MetadataCatalog, RGBDDatasetMapper, read_label,
                             read_pcd, register_all_builtin, register_coco_instances, register_ocid, register_osd,
                             register_tabletop)
from msm_plugin.data.io import read_palette_png, write_palette_png
from msm_plugin.scenegen import generate_dataset, tabletop_camera
from msm_plugin.data.transforms import depth_to_xyz
from helpers.tolerance import assert_close_scaled

REPO = Path(__file__).resolve().parents[2]
H, W = 60, 80
INTR = tabletop_camera(height=H, width=W)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("datasets")
    out = {}
    for fmt, n in (("tod", 2), ("ocid", 4), ("osd", 3), ("coco", 2)):
        out[fmt] = base / fmt
        generate_dataset(str(out[fmt]), fmt=fmt, num_scenes=n, seed=1, height=H, width=W,
                         pcd_data="binary_compressed" if fmt == "osd" else "binary")
    generate_dataset(str(out["tod"]), fmt="tod", num_scenes=1, seed=2, height=H, width=W, split="test")
    return out


@pytest.fixture
def mapper():
    return RGBDDatasetMapper(is_train=False)


def _register(name, fn, *args):
    fn(name, *args, overwrite=True)
    return DatasetCatalog.get(name)


def test_tabletop_counts_camera_and_masks(roots, mapper):
    dicts = _register("t_tod", register_tabletop, str(roots["tod"]))
    assert len(dicts) == 2 * 5  # views 2-6
    assert len(_register("t_tod_test", register_tabletop, str(roots["tod"]), "test")) == 5
    register_tabletop("t_tod_all", str(roots["tod"]), views=range(7), overwrite=True)
    assert len(DatasetCatalog.get("t_tod_all")) == 14
    d = dicts[0]
    assert d["camera"] == pytest.approx(INTR.as_dict()) and d["background_labels"] == [1]
    out = mapper(d)
    seg = read_label(d["label_file_name"])
    objects = sorted(set(np.unique(seg)) - {0, 1})
    masks = out["instances"]["masks"].numpy()
    assert masks.shape == (len(objects), H, W) and out["instances"]["classes"].tolist() == [1] * len(objects)
    for k, old in enumerate(objects):
        np.testing.assert_array_equal(masks[k], seg == old)
    assert (out["label"].numpy()[seg == 1] == 0).all()  # the table is background
    assert out["image"].dtype.is_floating_point is False and out["image"].shape == (3, H, W)
    bgr = cv2.imread(d["file_name"])
    np.testing.assert_array_equal(out["image"].numpy().transpose(1, 2, 0), bgr)


def test_ocid_label_conventions(roots, mapper):
    dicts = _register("t_ocid", register_ocid, str(roots["ocid"]))
    assert len(dicts) == sum(1 for _ in roots["ocid"].rglob("rgb/*.png"))
    kinds = {d["scene_type"] for d in dicts}
    assert kinds == {"table", "floor"}
    for d in dicts:
        raw = read_label(d["label_file_name"])
        lab = mapper(d)["label"].numpy()
        assert (lab[raw == 1] == 0).all()  # floor always background
        if d["scene_type"] == "table":
            assert d["background_labels"] == [1, 2] and (lab[raw == 2] == 0).all()
        else:
            assert d["background_labels"] == [1]
            assert (lab[raw == 2] > 0).all()  # in floor scenes id 2 is an object
        assert lab.max() == len(set(np.unique(raw)) - set(d["background_labels"]) - {0})


def test_ocid_scene_type_from_folder_not_substring(tmp_path):
    from msm_plugin.data.datasets import ocid_scene_type

    root = tmp_path / "tables_floor_data"
    assert ocid_scene_type(str(root / "ARID20" / "floor" / "top" / "seq01"), str(root)) == "floor"
    with pytest.raises(ValueError, match="no 'floor' or 'table'"):
        ocid_scene_type(str(root / "ARID20" / "tables" / "seq01"), str(root))


@pytest.mark.parametrize("fmt", ["ocid", "osd"])
def test_xyz_from_depth_matches_pcd(roots, fmt):
    register = register_ocid if fmt == "ocid" else register_osd
    for d in _register(f"t_{fmt}_xyz", register, str(roots[fmt])):
        depth = cv2.imread(d["depth_file_name"], cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        from_depth = depth_to_xyz(depth.astype(np.float32) / 1000.0, INTR.as_dict())
        pcd = read_pcd(d["pcd_file_name"])
        valid = depth > 0
        assert valid.mean() > 0.3
        np.testing.assert_array_equal(np.isnan(pcd.xyz[..., 2]), ~valid)
        assert_close_scaled(from_depth[valid], pcd.xyz[valid], 1e-5)
        np.testing.assert_array_equal(pcd.rgb, cv2.imread(d["file_name"])[..., ::-1])


def test_osd_labels_and_mapper(roots, mapper):
    dicts = _register("t_osd", register_osd, str(roots["osd"]))
    assert [Path(d["file_name"]).name for d in dicts] == ["learn0.png", "test0.png", "test1.png"]
    out = mapper(dicts[0])
    ann = read_label(dicts[0]["label_file_name"])
    np.testing.assert_array_equal(out["label"].numpy(), ann)  # already 0 background, 1..N objects
    xyz = out["xyz"].numpy()
    assert np.isfinite(xyz).all() and (xyz[2][ann > 0] > 0).mean() > 0.5


def test_coco_round_trip(roots, mapper):
    from pycocotools.coco import COCO
    from pycocotools import mask as mask_utils

    js = roots["coco"] / "annotations" / "coco_anns_synthetic_train.json"
    coco = COCO(str(js))
    assert len(coco.getImgIds()) == 2 and len(coco.getAnnIds()) > 0
    dicts = _register("t_coco", register_coco_instances, {"thing_classes": ["object"]}, str(js), str(roots["coco"]))
    assert MetadataCatalog.get("t_coco").thing_classes == ["object"]
    for d in dicts:
        out = mapper(d)
        masks = out["instances"]["masks"].numpy()
        anns = coco.loadAnns(coco.getAnnIds(imgIds=d["image_id"]))
        assert masks.shape[0] == len(anns)
        for m, a in zip(masks, anns):
            np.testing.assert_array_equal(m, coco.annToMask(a).astype(bool))
            assert a["bbox"] == pytest.approx(list(mask_utils.toBbox(a["segmentation"])))


def test_coco_polygons(tmp_path, mapper):
    img = np.zeros((20, 30, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "d.png"), np.full((20, 30), 700, np.uint16))
    js = {"images": [{"id": 5, "file_name": "a.png", "height": 20, "width": 30, "depth_file_name": "d.png",
                      "camera": {"fx": 30, "fy": 30, "cx": 15, "cy": 10}}],
          "annotations": [{"id": 1, "image_id": 5, "category_id": 1, "iscrowd": 0, "bbox": [2, 2, 8, 8],
                           "segmentation": [[2, 2, 10, 2, 10, 10, 2, 10]]}], "categories": [{"id": 1}]}
    (tmp_path / "a.json").write_text(json.dumps(js))
    d = _register("t_poly", register_coco_instances, {}, str(tmp_path / "a.json"), str(tmp_path))[0]
    out = mapper(d)
    assert out["instances"]["masks"].shape == (1, 20, 30) and 50 < out["instances"]["masks"].sum() < 100
    assert out["xyz"][2].max().item() == pytest.approx(0.7)


def test_catalog_overwrite_and_unknown(tmp_path):
    DatasetCatalog.register("t_dup", lambda: [{"a": 1}], overwrite=True)
    with pytest.raises(KeyError, match="already registered"):
        DatasetCatalog.register("t_dup", lambda: [])
    DatasetCatalog.register("t_dup", lambda: [{"a": 2}], overwrite=True)
    assert DatasetCatalog.get("t_dup") == [{"a": 2}]
    with pytest.raises(KeyError, match="not registered"):
        DatasetCatalog.get("t_nope")


def test_builtin_registration_is_lazy_and_reads_env(roots, monkeypatch, tmp_path):
    monkeypatch.setenv("MSM_DATASETS", str(tmp_path / "missing"))
    register_all_builtin()  # touches no file
    assert {"tabletop_train", "tabletop_test", "ocid", "osd"} <= set(DatasetCatalog.list())
    with pytest.raises(FileNotFoundError, match="missing"):
        DatasetCatalog.get("ocid")
    (tmp_path / "ds").mkdir()
    os.symlink(roots["osd"], tmp_path / "ds" / "OSD-0.2-depth")
    os.symlink(roots["tod"], tmp_path / "ds" / "tabletop")
    monkeypatch.setenv("MSM_DATASETS", str(tmp_path / "ds"))
    assert len(DatasetCatalog.get("osd")) == 3 and len(DatasetCatalog.get("tabletop_train")) == 10
    register_all_builtin()


def test_palette_png_round_trip_and_cv2_would_expand(tmp_path):
    lab = (np.arange(12 * 9).reshape(12, 9) % 7).astype(np.uint8)
    write_palette_png(str(tmp_path / "p.png"), lab)
    np.testing.assert_array_equal(read_palette_png(str(tmp_path / "p.png")), lab)
    np.testing.assert_array_equal(read_label(str(tmp_path / "p.png")), lab)
    assert cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_UNCHANGED).ndim == 3


def test_bad_samples_raise_naming_the_file(roots, tmp_path, mapper):
    d = _register("t_tod_bad", register_tabletop, str(roots["tod"]))[0]
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((H - 1, W), np.uint16))
    with pytest.raises(DataFileError, match="small.png"):
        mapper({**d, "depth_file_name": str(small)})
    d8 = tmp_path / "depth8.png"
    cv2.imwrite(str(d8), np.zeros((H, W), np.uint8))
    with pytest.raises(DataFileError, match="depth8.png.*uint16"):
        mapper({**d, "depth_file_name": str(d8)})
    broken = tmp_path / "broken.jpeg"
    broken.write_bytes(b"not an image")
    with pytest.raises(DataFileError, match="broken.jpeg"):
        mapper({**d, "file_name": str(broken)})
    with pytest.raises(DataFileError, match="nowhere.png"):
        mapper({**d, "label_file_name": str(tmp_path / "nowhere.png")})


def test_check_dataset_tool(roots, tmp_path):
    (tmp_path / "ds").mkdir()
    os.symlink(roots["ocid"], tmp_path / "ds" / "OCID-dataset")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, str(REPO / "tools" / "check_dataset.py"), "ocid", "--root", str(tmp_path / "ds")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 bad" in r.stdout
    label = next((roots["ocid"]).rglob("label/*.png"))
    bad_root = tmp_path / "bad"
    import shutil

    shutil.copytree(roots["ocid"], bad_root / "OCID-dataset")
    target = bad_root / "OCID-dataset" / label.relative_to(roots["ocid"])
    cv2.imwrite(str(target), np.zeros((5, 5), np.uint8))
    noisy = next(p for p in sorted((bad_root / "OCID-dataset").rglob("label/*.png")) if p != target)
    cv2.imwrite(str(noisy), (np.arange(H * W).reshape(H, W) % 400 + 3).astype(np.uint16))  # 400 ids of noise
    r = subprocess.run([sys.executable, str(REPO / "tools" / "check_dataset.py"), "ocid", "--root", str(bad_root)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 1 and "2 bad" in r.stdout and target.name in r.stdout
    assert f"{noisy.name}' has 400 object ids, more than max_instances=255" in r.stdout


def _check_dataset(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, str(REPO / "tools" / "check_dataset.py"), *args],
                          capture_output=True, text=True, env=env, timeout=120)


def test_check_dataset_refuses_an_empty_dataset(tmp_path):
    (tmp_path / "OCID-dataset").mkdir()
    r = _check_dataset("ocid", "--root", str(tmp_path))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "'ocid' has no samples" in lines[0] and "OCID-dataset" in lines[0], r.stderr


def test_coco_annotation_without_image_id_names_file_index_and_key(tmp_path):
    js = {"images": [{"id": 1, "file_name": "a.png", "height": 4, "width": 4}],
          "annotations": [{"id": 7, "image_id": 1, "segmentation": [[0, 0, 2, 0, 2, 2]]},
                          {"id": 8, "segmentation": [[0, 0, 2, 0, 2, 2]]}]}
    ann = tmp_path / "UOAIS-Sim" / "annotations"
    ann.mkdir(parents=True)
    (ann / "coco_anns_uoais_sim_train.json").write_text(json.dumps(js))
    msg = r"coco_anns_uoais_sim_train.json.*annotations\[1\] \(id 8\) lacks 'image_id'"
    from msm_plugin.data.datasets import load_coco_json

    with pytest.raises(ValueError, match=msg):
        load_coco_json(str(ann / "coco_anns_uoais_sim_train.json"), str(tmp_path))
    r = _check_dataset("uoais_sim_train", "--root", str(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    import re

    assert re.search(msg, r.stderr) and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = _check_dataset("uoais_sim_train", "--root", str(tmp_path), "--debug")
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_low_bit_depth_palette_pngs_are_read_as_indices(tmp_path):
    from PIL import Image

    lab = (np.arange(H * W).reshape(H, W) % 5).astype(np.uint8)
    im = Image.fromarray(lab, mode="P")
    im.putpalette(bytes(range(48)))
    im.save(str(tmp_path / "p4.png"), bits=4)  # a 4-bit palette PNG, as some labelling tools write
    np.testing.assert_array_equal(read_label(str(tmp_path / "p4.png")), lab)
    with pytest.raises(DataFileError, match="not a PNG"):
        (tmp_path / "x.png").write_bytes(b"not a png")
        read_palette_png(str(tmp_path / "x.png"))
