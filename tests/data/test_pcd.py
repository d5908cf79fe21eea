"""PCD reader/writer and the LZF codec."""
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from msm_plugin.data import pcd
from msm_plugin.data.pcd import PCDError, lzf_compress, lzf_decompress, read_pcd, read_pcd_header, write_pcd
from helpers.tolerance import assert_close_scaled

BACKENDS = ["python"] + (["c"] if pcd._clzf is not None else [])


def _naive_lzf(data: bytes) -> bytes:
    """A tiny greedy LZF encoder with back-references (test reference, slow but valid)."""
    out, lit, i = bytearray(), bytearray(), 0

    def flush():
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < len(data):
        best_len, best_off = 0, 0
        for off in range(1, min(i, 8191) + 1):
            n = 0
            while i + n < len(data) and n < 264 and data[i - off + n] == data[i + n]:
                n += 1
            if n > best_len:
                best_len, best_off = n, off
        if best_len >= 3:
            flush()
            ln, o = best_len - 2, best_off - 1
            if ln < 7:
                out.append((ln << 5) | (o >> 8))
            else:
                out.append((7 << 5) | (o >> 8))
                out.append(ln - 7)
            out.append(o & 0xFF)
            i += best_len
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def _back_references(stream: bytes) -> int:
    """How many back-references an LZF stream holds (walks its control bytes)."""
    i, refs = 0, 0
    while i < len(stream):
        ctrl = stream[i]
        if ctrl < 32:
            i += ctrl + 2
        else:
            refs += 1
            i += 3 if ctrl >> 5 == 7 else 2
    return refs


@pytest.mark.parametrize("backend", BACKENDS)
def test_lzf_known_stream_with_overlapping_back_reference(backend):
    # "abc" literal, then a back-reference of length 9 at distance 3 (overlapping copy).
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])
    assert lzf_decompress(stream, 12, backend=backend) == b"abcabcabcabc"


@settings(max_examples=25, deadline=None)
@given(st.binary(min_size=0, max_size=200), st.integers(1, 4))
def test_lzf_round_trip(data, repeat):
    data = data * repeat
    for backend in BACKENDS:
        assert lzf_decompress(_naive_lzf(data), len(data), backend=backend) == data
        for writer in BACKENDS:
            assert lzf_decompress(lzf_compress(data, backend=writer), len(data), backend=backend) == data


@pytest.mark.parametrize("backend", BACKENDS)
def test_lzf_rejects_wrong_size_and_bad_reference(backend):
    with pytest.raises(PCDError, match="header says"):
        lzf_decompress(lzf_compress(b"hello"), 6, backend=backend)
    with pytest.raises(PCDError, match="header says"):
        lzf_decompress(lzf_compress(b"hello"), 4, backend=backend)
    with pytest.raises(PCDError, match="before the start|corrupt"):
        lzf_decompress(bytes([(1 << 5), 10]), 3, backend=backend)


def _pcl_like_cloud(h, w, seed=0):
    """An organised cloud as a depth camera gives it: a smooth surface, NaN holes in runs
    (what makes PCL's LZF stream full of back-references), and colour."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 0.8 + 0.001 * v
    xyz = np.stack([(u - w / 2) * z / 600.0, (v - h / 2) * z / 600.0, z], axis=-1).astype(np.float32)
    xyz[h // 3: h // 2, : w // 4] = np.nan
    xyz[:, -3:] = np.nan
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200
    rgb[h // 2:, :, 1] = rng.integers(0, 4, size=(h - h // 2, w))
    return xyz, rgb


def _write_compressed(path, xyz, rgb, compress):
    """A binary_compressed file as PCL writes it (field-major x, y, z, rgb), LZF by ``compress``."""
    h, w = xyz.shape[:2]
    c = rgb.reshape(-1, 3).astype(np.uint32)
    packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)
    raw = b"".join(np.ascontiguousarray(col, dtype="<f4").tobytes()
                   for col in (*xyz.reshape(-1, 3).T, packed))
    comp = compress(raw)
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\n"
              f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {h * w}\nDATA binary_compressed\n").encode()
    path.write_bytes(header + struct.pack("<II", len(comp), len(raw)) + comp)
    return comp


@pytest.mark.parametrize("backend", BACKENDS)
def test_reads_compressed_clouds_with_back_references(tmp_path, backend, monkeypatch):
    monkeypatch.setenv(pcd.LZF_ENV, backend)
    xyz, rgb = _pcl_like_cloud(12, 16)
    comp = _write_compressed(tmp_path / "ours.pcd", xyz, rgb, _naive_lzf)
    assert _back_references(comp) > 10
    pc = read_pcd(str(tmp_path / "ours.pcd"))
    np.testing.assert_array_equal(np.isnan(pc.xyz), np.isnan(xyz))
    np.testing.assert_array_equal(np.nan_to_num(pc.xyz), np.nan_to_num(xyz))
    np.testing.assert_array_equal(pc.rgb, rgb)


@pytest.mark.skipif(pcd._clzf is None, reason="python-lzf is not installed")
@pytest.mark.parametrize("backend,size", [("c", (480, 640)), ("python", (120, 160))])
def test_reads_a_cloud_compressed_by_liblzf(tmp_path, backend, size, monkeypatch):
    # liblzf's own compressor, as PCL uses it (640 x 480 for the C decoder; smaller for the
    # slow pure-Python one); both decoders read it
    monkeypatch.setenv(pcd.LZF_ENV, backend)
    xyz, rgb = _pcl_like_cloud(*size)
    comp = _write_compressed(tmp_path / "pcl.pcd", xyz, rgb, lambda raw: pcd._clzf.compress(raw, len(raw)))
    assert _back_references(comp) > 100
    pc = read_pcd(str(tmp_path / "pcl.pcd"))
    np.testing.assert_array_equal(np.nan_to_num(pc.xyz, nan=-7.0), np.nan_to_num(xyz, nan=-7.0))
    np.testing.assert_array_equal(pc.rgb, rgb)


def test_lzf_backend_choice(monkeypatch):
    monkeypatch.delenv(pcd.LZF_ENV, raising=False)
    assert pcd.lzf_backend() == ("c" if pcd._clzf is not None else "python")
    monkeypatch.setenv(pcd.LZF_ENV, "python")
    assert pcd.lzf_backend() == "python"
    assert pcd.lzf_backend("auto") in ("c", "python")
    monkeypatch.setenv(pcd.LZF_ENV, "zstd")
    with pytest.raises(ValueError, match="MSM_PCD_LZF"):
        pcd.lzf_backend()
    # without python-lzf: auto falls back to the pure-Python codec, "c" is refused
    monkeypatch.setattr(pcd, "_clzf", None)
    monkeypatch.delenv(pcd.LZF_ENV)
    assert pcd.lzf_backend() == "python"
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])
    assert lzf_decompress(stream, 12) == b"abcabcabcabc"
    with pytest.raises(ImportError, match="python-lzf"):
        pcd.lzf_backend("c")


@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, kind):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(5, 7, 3)).astype(np.float32)
    xyz[1, 2] = np.nan
    rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    rgb[0, 0] = (255, 255, 255)
    path = tmp_path / f"c_{kind}.pcd"
    write_pcd(str(path), xyz, rgb, data=kind)
    pc = read_pcd(str(path))
    assert pc.xyz.shape == (5, 7, 3) and pc.header.data == kind
    np.testing.assert_array_equal(np.isnan(pc.xyz), np.isnan(xyz))
    np.testing.assert_array_equal(np.nan_to_num(pc.xyz), np.nan_to_num(xyz))
    np.testing.assert_array_equal(pc.rgb, rgb)
    assert read_pcd_header(str(path)).width == 7


def test_pcd_without_rgb(tmp_path):
    xyz = np.arange(24, dtype=np.float32).reshape(2, 4, 3)
    write_pcd(str(tmp_path / "a.pcd"), xyz, data="binary")
    pc = read_pcd(str(tmp_path / "a.pcd"))
    assert pc.rgb is None
    np.testing.assert_array_equal(pc.xyz, xyz)


def test_pcd_reads_pcl_style_ascii_with_integer_rgb_and_padding_fields(tmp_path):
    text = ("VERSION .7\nFIELDS x y z rgb _\nSIZE 4 4 4 4 1\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
            "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
            "0.1 0.2 0.3 16711680 0\nnan nan nan 255 0\n")
    (tmp_path / "p.pcd").write_text(text)
    pc = read_pcd(str(tmp_path / "p.pcd"))
    assert_close_scaled(pc.xyz[0, 0], [0.1, 0.2, 0.3], 1e-6)  # float32 of the text values
    assert np.isnan(pc.xyz[0, 1]).all()
    assert pc.rgb[0, 0].tolist() == [255, 0, 0] and pc.rgb[0, 1].tolist() == [0, 0, 255]


@pytest.mark.parametrize("change,field", [
    (("DATA binary", "DATA binary_lz4"), "DATA"),
    (("TYPE F F F", "TYPE F F X"), "TYPE"),
    (("SIZE 4 4 4", "SIZE 4 4"), "SIZE"),
    (("FIELDS x y z", "FIELDS x y w"), "'z'"),
    (("POINTS 6", "POINTS 7"), "POINTS"),
    (("VERSION 0.7", "VERSION 0.7\nCOLOR 1"), "COLOR"),
])
def test_pcd_refuses_unsupported_headers(tmp_path, change, field):
    path = tmp_path / "bad.pcd"
    write_pcd(str(path), np.zeros((2, 3, 3), np.float32), data="binary")
    raw = path.read_bytes()
    head, body = raw.split(b"DATA binary\n", 1)
    head = (head + b"DATA binary\n").decode().replace(*change).encode()
    path.write_bytes(head + body)
    with pytest.raises(PCDError) as e:
        read_pcd(str(path))
    assert "bad.pcd" in str(e.value) and field in str(e.value)


def test_pcd_truncated_binary_and_compressed(tmp_path):
    for kind in ("binary", "binary_compressed"):
        path = tmp_path / f"t_{kind}.pcd"
        write_pcd(str(path), np.ones((4, 4, 3), np.float32), data=kind)
        path.write_bytes(path.read_bytes()[:-10])
        with pytest.raises(PCDError, match=f"t_{kind}.pcd"):
            read_pcd(str(path))


def test_pcd_binary_compressed_is_field_major(tmp_path):
    xyz = np.arange(12, dtype=np.float32).reshape(1, 4, 3)
    path = tmp_path / "fm.pcd"
    write_pcd(str(path), xyz, data="binary_compressed")
    body = path.read_bytes().split(b"DATA binary_compressed\n", 1)[1]
    csize, usize = struct.unpack("<II", body[:8])
    raw = np.frombuffer(lzf_decompress(body[8:8 + csize], usize), dtype="<f4")
    np.testing.assert_array_equal(raw[:4], xyz[0, :, 0])  # all x first, then y, then z
