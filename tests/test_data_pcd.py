"""PCD reader/writer and the LZF codec."""
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from msm_plugin.data.pcd import PCDError, lzf_compress, lzf_decompress, read_pcd, read_pcd_header, write_pcd
from tolerance import assert_close_scaled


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


def test_lzf_known_stream_with_overlapping_back_reference():
    # "abc" literal, then a back-reference of length 9 at distance 3 (overlapping copy).
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])
    assert lzf_decompress(stream, 12) == b"abcabcabcabc"


@settings(max_examples=40, deadline=None)
@given(st.binary(min_size=0, max_size=300), st.integers(1, 4))
def test_lzf_round_trip(data, repeat):
    data = data * repeat
    assert lzf_decompress(_naive_lzf(data), len(data)) == data
    assert lzf_decompress(lzf_compress(data), len(data)) == data


def test_lzf_rejects_wrong_size_and_bad_reference():
    with pytest.raises(PCDError, match="header says"):
        lzf_decompress(lzf_compress(b"hello"), 6)
    with pytest.raises(PCDError, match="before the start"):
        lzf_decompress(bytes([(1 << 5), 10]), 3)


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
