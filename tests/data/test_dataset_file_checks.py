"""Bad dataset files are refused before they are decoded, each with a message naming the file
and the entry: truncated or oversized images, label noise, malformed .pcd headers, COCO
paths leaving the root, duplicate ids, orphan annotations, bad polygons, incomplete
scene descriptions and an unusable datasets root."""
import json
import struct
import zlib

import cv2
import numpy as np
import pytest

from msm_plugin.data import RGBDDatasetMapper
from msm_plugin.data.datasets import load_coco_json, load_tabletop
from msm_plugin.data.io import (DataFileError, check_label_ids, read_depth_mm, read_image_bgr, read_label,
                                write_palette_png)
from msm_plugin.data.mapper import labels_from_annotations
from msm_plugin.data.pcd import PCDError, lzf_decompress, read_pcd, read_pcd_header
from msm_plugin.utils.errors import UserFacingError


def _png_header_only(path, width, height):
    """A PNG whose IHDR claims width x height, with one empty IDAT and its IEND (a few dozen bytes)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) +
                     chunk(b"IEND", b""))


def test_truncated_png_and_jpeg_are_refused(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (32, 40, 3), dtype=np.uint8)
    for ext in ("png", "jpeg"):
        whole = tmp_path / f"whole.{ext}"
        cv2.imwrite(str(whole), img)
        assert read_image_bgr(str(whole)).shape == (32, 40, 3)
        cut = tmp_path / f"cut.{ext}"
        cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
        (tmp_path / f"padded.{ext}").write_bytes(whole.read_bytes() + b"\x00" * 16)  # bytes after the end: fine
        assert read_image_bgr(str(tmp_path / f"padded.{ext}")).shape == (32, 40, 3)
        if ext == "jpeg":
            assert cv2.imread(str(cut)) is not None  # what OpenCV alone gives: grey rows, no error
        with pytest.raises(DataFileError, match=rf"'.*cut\.{ext}' is a truncated"):
            read_image_bgr(str(cut))
    depth = tmp_path / "d.png"
    cv2.imwrite(str(depth), np.full((8, 8), 700, np.uint16))
    (tmp_path / "dcut.png").write_bytes(depth.read_bytes()[:-12])
    with pytest.raises(DataFileError, match=r"depth file .*dcut\.png' is a truncated PNG"):
        read_depth_mm(str(tmp_path / "dcut.png"))


def test_a_huge_frame_is_refused_from_its_header(tmp_path, monkeypatch):
    big = tmp_path / "big.png"
    _png_header_only(big, 15000, 15000)
    assert big.stat().st_size < 100
    for reader in (read_image_bgr, read_depth_mm, read_label):
        with pytest.raises(DataFileError, match=r"big\.png' is 15000 x 15000 pixels, more than the limit of "
                                                r"50,000,000 \(MSM_MAX_IMAGE_PIXELS\)"):
            reader(str(big))
    small = tmp_path / "small.jpeg"
    cv2.imwrite(str(small), np.zeros((20, 30, 3), np.uint8))
    monkeypatch.setenv("MSM_MAX_IMAGE_PIXELS", "500")  # 20 x 30 = 600 pixels
    with pytest.raises(DataFileError, match=r"small\.jpeg' is 30 x 20 pixels, more than the limit of 500"):
        read_image_bgr(str(small))
    monkeypatch.setenv("MSM_MAX_IMAGE_PIXELS", "600")
    assert read_image_bgr(str(small)).shape == (20, 30, 3)


def test_label_noise_is_refused_by_the_shared_label_reader(tmp_path):
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(0).integers(1, 65535, (200, 225), dtype=np.uint16))
    with pytest.raises(DataFileError, match=r"noise\.png' has \d{5} object ids, more than max_instances=255"):
        read_label(str(noise))
    assert read_label(str(noise), max_instances=None).shape == (200, 225)
    ok = tmp_path / "ok.png"
    write_palette_png(str(ok), np.arange(20 * 13).reshape(20, 13) % 256)  # 255 object ids and 0
    assert read_label(str(ok)).max() == 255
    with pytest.raises(DataFileError, match="256 object ids"):
        check_label_ids(np.arange(257).reshape(1, -1), "x.png")
    check_label_ids(np.arange(257).reshape(1, -1), "x.png", background_labels=[1])  # the table is no object


def _pcd(path, header_lines, body=b""):
    path.write_bytes(("\n".join(header_lines) + "\n").encode() + body)
    return str(path)


_BASE = ["VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1", "WIDTH 2", "HEIGHT 1",
         "VIEWPOINT 0 0 0 1 0 0 0", "POINTS 2", "DATA binary"]


@pytest.mark.parametrize("change, message", [
    ({"WIDTH": "WIDTH 0", "POINTS": "POINTS 0"}, r"WIDTH 0 x HEIGHT 1: both must be >= 1"),
    ({"WIDTH": "WIDTH -2", "POINTS": "POINTS -2"}, r"WIDTH -2 x HEIGHT 1: both must be >= 1"),
    ({"VIEWPOINT": "VIEWPOINT 0 0 abc 1 0 0 0"}, r"VIEWPOINT must be 7 numbers .*got 0 0 abc 1 0 0 0"),
    ({"VIEWPOINT": "VIEWPOINT 0 0 0 1"}, r"VIEWPOINT must be 7 numbers"),
    ({"FIELDS": "FIELDS x y x"}, r"FIELDS names x more than once"),
    ({"WIDTH": "WIDTH 2\nWIDTH 3"}, r"two WIDTH lines"),
    ({"WIDTH": "WIDTH two"}, r"header WIDTH must be integers, got two"),
])
def test_pcd_header_errors_name_the_file(tmp_path, change, message):
    lines = [change.get(line.split()[0], line) for line in _BASE]
    path = _pcd(tmp_path / "c.pcd", lines, np.zeros(6, "<f4").tobytes())
    with pytest.raises(PCDError, match=rf"c\.pcd: .*{message}"):
        read_pcd_header(path)


@pytest.mark.parametrize("backend", ["c", "python"])
def test_a_compressed_pcd_claiming_gigabytes_is_refused_before_decompressing(tmp_path, backend, monkeypatch):
    pytest.importorskip("lzf") if backend == "c" else None
    monkeypatch.setenv("MSM_PCD_LZF", backend)
    compressed = {"DATA": "DATA binary_compressed"}
    # 4.3 GB claimed by a 134-byte file: more points than any frame
    huge = {**compressed, "WIDTH": "WIDTH 300000", "HEIGHT": "HEIGHT 1200", "POINTS": "POINTS 360000000"}
    path = _pcd(tmp_path / "huge.pcd", [huge.get(l.split()[0], l) for l in _BASE], struct.pack("<II", 10, 4_294_967_295))
    with pytest.raises(PCDError, match=r"huge\.pcd: WIDTH 300000 x HEIGHT 1200 is more than the limit"):
        read_pcd(path)
    # 12 MB claimed (within the frame limit) from 10 compressed bytes: more than LZF can expand to
    dense = {**compressed, "WIDTH": "WIDTH 1000", "HEIGHT": "HEIGHT 1000", "POINTS": "POINTS 1000000"}
    path = _pcd(tmp_path / "dense.pcd", [dense.get(l.split()[0], l) for l in _BASE],
                struct.pack("<II", 10, 12_000_000) + b"\x00" * 10)
    with pytest.raises(PCDError, match=r"dense\.pcd: LZF stream of 10 bytes cannot decode to the 12000000 bytes"):
        read_pcd(path)
    with pytest.raises(PCDError, match="cannot decode"):
        lzf_decompress(b"\x00" * 134, 4_300_000_000, backend)


def _coco(tmp_path, images, annotations):
    path = tmp_path / "a.json"
    path.write_text(json.dumps({"images": images, "annotations": annotations}))
    return str(path)


def _image(i, name="a.png", **extra):
    return {"id": i, "file_name": name, "height": 8, "width": 8, **extra}


_SQUARE = [[1, 1, 6, 1, 6, 6, 1, 6]]


def test_coco_paths_outside_the_root_are_refused_unless_allowed(tmp_path, monkeypatch):
    root = tmp_path / "root"
    monkeypatch.delenv("MSM_ALLOW_OUTSIDE_ROOT", raising=False)
    cases = [(_image(1, "../secret.png"), r"file_name '../secret.png' lies outside"),
             (_image(1, "/etc/x.png"), r"file_name '/etc/x.png' lies outside"),
             (_image(1, "sub/../../x.png"), r"file_name 'sub/../../x.png' lies outside"),
             (_image(1, depth_file_name="../d.png"), r"depth_file_name '../d.png' lies outside")]
    for image, message in cases:
        js = _coco(tmp_path, [image], [])
        with pytest.raises(DataFileError, match=r"a\.json': images\[0\] \(id 1\) " + message + r".*allow_outside_root=True"):
            load_coco_json(js, str(root))
    js = _coco(tmp_path, [_image(1, "../elsewhere/a.png"), _image(2, "sub/./b.png")], [])
    assert load_coco_json(js, str(root), allow_outside_root=True)[0]["file_name"] == str(root / "../elsewhere/a.png")
    monkeypatch.setenv("MSM_ALLOW_OUTSIDE_ROOT", "1")
    assert len(load_coco_json(js, str(root))) == 2
    assert len(load_coco_json(_coco(tmp_path, [_image(2, "sub/b.png")], []), str(root), allow_outside_root=False)) == 1


def test_coco_duplicate_ids_orphans_and_missing_image_id_are_refused(tmp_path):
    js = _coco(tmp_path, [_image(1), _image(1, "b.png")], [])
    with pytest.raises(DataFileError, match=r"images\[1\] has id 1, as images\[0\] does; image ids must be unique"):
        load_coco_json(js, str(tmp_path))
    js = _coco(tmp_path, [_image(1)], [{"id": 5, "image_id": 1, "segmentation": _SQUARE},
                                       {"id": 6, "image_id": 2, "segmentation": _SQUARE}])
    with pytest.raises(DataFileError, match=r"annotations\[1\] \(id 6\) has image_id 2, which no image has"):
        load_coco_json(js, str(tmp_path))
    js = _coco(tmp_path, [_image(1)], [{"id": 5, "segmentation": _SQUARE}])
    with pytest.raises(UserFacingError, match=r"annotations\[0\] \(id 5\) lacks 'image_id'"):
        load_coco_json(js, str(tmp_path))  # a one-line error in training too, not a ValueError traceback


@pytest.mark.parametrize("polygon, message", [
    ([1, 1, 6, 1, float("nan"), 6], "not finite"),
    ([1, 1, 6, 1, float("inf"), 6], "not finite"),
    ([1, 1, 1e12, 1, 6, 6], r"point \(1e\+12, 1\), far outside the 8 x 8 image"),
    ([1, 1, 6, 1, 6, 6, 1], "has 7 coordinates; a polygon needs an even number"),
    ([1, 1, 6, 1], "has 4 coordinates"),
    ([1, 1, "6", 1, 6, 6], "must be a list of numbers"),
])
def test_bad_polygons_are_refused_before_decoding(polygon, message):
    anns = [{"segmentation": _SQUARE, "id": 3}, {"segmentation": [polygon], "id": 4}]
    with pytest.raises(DataFileError, match=rf"^img\.png: annotation 2 \(id 4\): polygon 0 .*{message}"):
        labels_from_annotations(anns, 8, 8, "img.png")
    ok = labels_from_annotations([{"segmentation": [[-8, -8, 16, -8, 16, 16]]}], 8, 8, "img.png")  # within a margin
    assert ok.max() == 1


@pytest.mark.parametrize("rle, message", [
    ({"size": [100000, 100000], "counts": "PPYo1"}, r"RLE size \[100000, 100000\] is not the image's \[8, 8\]"),
    ({"size": [8, 8], "counts": [10, 2**40]}, r"RLE counts sum to \d+, not 8 x 8 = 64"),
    ({"size": [8, 8], "counts": [10, -4, 58]}, r"RLE counts must be non-negative integers"),
    ({"counts": "abc"}, r"segmentation must be polygons or an RLE"),
])
def test_bad_rles_are_refused_before_decoding(rle, message):
    with pytest.raises(DataFileError, match=rf"^img\.png: annotation 1: {message}"):
        labels_from_annotations([{"segmentation": rle}], 8, 8, "img.png")
    assert labels_from_annotations([{"segmentation": {"size": [8, 8], "counts": [10, 4, 50]}}], 8, 8, "i").sum() == 4


@pytest.mark.parametrize("intrinsics, message", [
    ({"fx": 50, "fy": 50, "cx": 16, "cy": 12, "width": 32}, r"camera_intrinsics lacks 'height'"),
    ({"fx": "abc", "fy": 50, "cx": 16, "cy": 12, "width": 32, "height": 24}, r"camera_intrinsics 'fx' is 'abc', not a number"),
    ({"fx": 50, "fy": 50, "cx": 16, "cy": 12, "width": 32, "height": 2.5}, r"'height' is 2.5, not a positive integer"),
])
def test_tabletop_scene_description_errors_name_the_file_and_key(tmp_path, intrinsics, message):
    scene = tmp_path / "training_set" / "scene_00000"
    scene.mkdir(parents=True)
    (scene / "scene_description.txt").write_text(json.dumps({"camera_intrinsics": intrinsics}))
    with pytest.raises(DataFileError, match=r"scene_00000/scene_description\.txt': .*" + message):
        load_tabletop(str(tmp_path))


def test_a_datasets_root_that_is_a_file_is_named(tmp_path):
    from msm_plugin.scenegen.datasets import synthetic_tabletop_dicts

    (tmp_path / "file").write_text("x")
    with pytest.raises(UserFacingError, match=r"datasets root '.*file' \(\$MSM_DATASETS\): '.*file' is a file"):
        synthetic_tabletop_dicts(root=str(tmp_path / "file"), num_scenes=1, height=16, width=16, progress=False)


def test_a_read_only_datasets_root_is_named(tmp_path, monkeypatch):
    from msm_plugin.scenegen import cache
    from msm_plugin.scenegen.datasets import synthetic_tabletop_dicts

    def refuse(*args, **kwargs):  # what a read-only folder gives (the tests may run as root, who may write)
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(cache, "_generate", refuse)
    with pytest.raises(UserFacingError, match=r"cannot write the synthetic set into '.*ro/synthetic_tabletop/.*' "
                                              r"\(Permission denied\): make the datasets root"):
        synthetic_tabletop_dicts(root=str(tmp_path / "ro"), num_scenes=1, height=16, width=16, progress=False)


@pytest.mark.parametrize("crop", ["min_instance_pixels", "resize"])
def test_the_mapper_renumbers_ids_after_a_middle_one_is_removed(tmp_path, crop):
    """Object 2 of 3 disappears (too small, or lost in the resize): the output ids are 1, 2 and
    masks[1] is the former object 3."""
    h, w = 32, 32
    label = np.zeros((h, w), np.uint16)
    label[2:12, 2:12] = 1
    label[21, 21] = 2  # one pixel, not on the 8 x 8 grid of the resize: removed
    label[16:30, 2:14] = 3
    for name, img in (("rgb.png", np.full((h, w, 3), 90, np.uint8)), ("depth.png", np.full((h, w), 800, np.uint16)),
                      ("label.png", label)):
        cv2.imwrite(str(tmp_path / name), img)
    d = {"file_name": str(tmp_path / "rgb.png"), "depth_file_name": str(tmp_path / "depth.png"),
         "label_file_name": str(tmp_path / "label.png"), "height": h, "width": w, "image_id": 0,
         "camera": {"fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 16.0}}
    kw = {"min_instance_pixels": 4} if crop == "min_instance_pixels" else {"image_size": (8, 8)}
    out = RGBDDatasetMapper(is_train=False, **kw)(d)
    assert sorted(np.unique(out["label"].numpy()).tolist()) == [0, 1, 2]
    masks = out["instances"]["masks"].numpy()
    assert masks.shape[0] == 2 and masks.any(axis=(1, 2)).all()
    third = cv2.resize(label, masks.shape[:0:-1], interpolation=cv2.INTER_NEAREST) == 3 if crop == "resize" else label == 3
    assert np.array_equal(masks[1], third)
