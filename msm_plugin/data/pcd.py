"""Organised point clouds in the Point Cloud Library's .pcd format (read and write).

Supports DATA ascii, binary and binary_compressed (LZF, field-major). LZF goes through
python-lzf (liblzf in C) when it is installed, else through the pure-Python codec here
(about 0.6 s for a 640 x 480 cloud instead of a few ms); ``MSM_PCD_LZF=python`` forces the
pure-Python one, ``MSM_PCD_LZF=c`` requires python-lzf. The pure-Python compressor emits
literal runs only, which any LZF decoder accepts.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from msm_plugin.utils.errors import UserFacingError
from msm_plugin.utils.file_io import atomic_write

try:  # liblzf's C codec (the python-lzf package)
    import lzf as _clzf
except ImportError:  # pragma: no cover - depends on the install
    _clzf = None

LZF_ENV = "MSM_PCD_LZF"
LZF_BACKENDS = ("auto", "c", "python")
# An LZF back-reference (3 bytes) copies at most 264 bytes: no stream decodes to more than 88x its size.
LZF_MAX_RATIO = 88

_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
          ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
_DATA_KINDS = ("ascii", "binary", "binary_compressed")


class PCDError(UserFacingError, ValueError):
    """A .pcd file this reader cannot read; the message names the file and the field."""


@dataclass
class PCDHeader:
    fields: list
    sizes: list
    types: list
    counts: list
    width: int
    height: int
    points: int
    data: str
    viewpoint: tuple = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


@dataclass
class PointCloud:
    """An organised cloud. xyz: (H, W, 3) float32 metres, NaN where invalid; rgb: (H, W, 3) uint8
    in RGB order, or None when the file has no rgb/rgba field."""

    xyz: np.ndarray
    rgb: Optional[np.ndarray]
    header: PCDHeader


def lzf_backend(backend: Optional[str] = None) -> str:
    """The LZF codec in use: "c" (python-lzf) or "python". ``backend`` None reads the
    ``MSM_PCD_LZF`` environment variable ("auto" when unset): "auto" takes python-lzf when
    it is installed."""
    choice = (backend if backend is not None else os.environ.get(LZF_ENV, "auto")).strip().lower() or "auto"
    if choice not in LZF_BACKENDS:
        raise ValueError(f"LZF backend must be one of {LZF_BACKENDS} ({LZF_ENV}), got {choice!r}")
    if choice == "c" and _clzf is None:
        raise ImportError(f"{LZF_ENV}=c needs the python-lzf package (pip install python-lzf)")
    if choice == "auto":
        return "c" if _clzf is not None else "python"
    return choice


def lzf_decompress(data: bytes, expected_size: int, backend: Optional[str] = None) -> bytes:
    """Decode an LZF stream (liblzf format) into exactly ``expected_size`` bytes.

    ``backend``: "auto" (default: python-lzf if installed), "c" or "python"; None reads
    ``MSM_PCD_LZF`` (see ``lzf_backend``). Raises PCDError on a corrupt or mis-sized stream,
    and before any allocation when ``expected_size`` is more than ``len(data)`` can decode to."""
    if expected_size > LZF_MAX_RATIO * len(data) + 64:
        raise PCDError(f"LZF stream of {len(data)} bytes cannot decode to the {expected_size} bytes the header "
                       f"says (at most {LZF_MAX_RATIO}x): the header or the file is corrupt")
    if lzf_backend(backend) == "c":
        if expected_size == 0:
            out = b""
        else:
            try:
                out = _clzf.decompress(bytes(data), expected_size)
            except ValueError:
                raise PCDError("LZF stream is corrupt (python-lzf could not decode it)") from None
        if out is None:
            raise PCDError(f"LZF stream decodes to more than {expected_size} bytes, the size the header says")
        if len(out) != expected_size:
            raise PCDError(f"LZF stream decoded to {len(out)} bytes, header says {expected_size}")
        return out
    return _lzf_decompress_python(data, expected_size)


def _lzf_decompress_python(data: bytes, expected_size: int) -> bytes:
    """The pure-Python LZF decoder (the fallback)."""
    out = bytearray()
    src = memoryview(data)
    i, n = 0, len(data)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise PCDError("LZF stream truncated inside a literal run")
            out += src[i:i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise PCDError("LZF stream truncated in a back-reference length")
            length += src[i]
            i += 1
        if i >= n:
            raise PCDError("LZF stream truncated in a back-reference offset")
        ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise PCDError("LZF back-reference points before the start of the output")
        dist = len(out) - ref
        if dist >= length:
            out += out[ref:ref + length]
        else:  # overlapping copy repeats the last `dist` bytes
            pattern = bytes(out[ref:])
            reps = -(-length // dist)
            out += (pattern * reps)[:length]
        if len(out) > expected_size:
            break
    if len(out) != expected_size:
        raise PCDError(f"LZF stream decoded to {len(out)} bytes, header says {expected_size}")
    return bytes(out)


def lzf_compress(data: bytes, backend: Optional[str] = None) -> bytes:
    """Encode ``data`` as a valid LZF stream: liblzf's compressor with the "c" backend
    (see ``lzf_backend``), else literal runs of at most 32 bytes each."""
    n = len(data)
    if n == 0:
        return b""
    if lzf_backend(backend) == "c":
        # liblzf needs room for incompressible input: 1 control byte per 32 literals
        out = _clzf.compress(bytes(data), n + n // 32 + 16)
        if out is not None:
            return out
    arr = np.frombuffer(data, dtype=np.uint8)
    full, rest = divmod(n, 32)
    body = np.empty((full, 33), dtype=np.uint8)
    body[:, 0] = 31
    body[:, 1:] = arr[: full * 32].reshape(full, 32)
    out = body.tobytes()
    if rest:
        out += bytes([rest - 1]) + data[full * 32:]
    return out


def _parse_header(path: str, fh) -> PCDHeader:
    values: dict = {}
    while True:
        line = fh.readline()
        if not line:
            raise PCDError(f"{path}: header ended before a DATA line")
        text = line.decode("ascii", errors="replace").strip()
        if not text or text.startswith("#"):
            continue
        key, _, rest = text.partition(" ")
        key = key.upper()
        if key not in _HEADER_KEYS:
            raise PCDError(f"{path}: unsupported header field {key!r}")
        if key in values:
            raise PCDError(f"{path}: the header has two {key} lines")
        values[key] = rest.split()
        if key == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA"):
        if key not in values:
            raise PCDError(f"{path}: header lacks the {key} field")
    fields = values["FIELDS"]
    n = len(fields)
    for key in ("WIDTH", "HEIGHT", "POINTS", "DATA"):
        if key in values and len(values[key]) != 1:
            raise PCDError(f"{path}: header {key} must be one value, got {' '.join(values[key]) or 'none'}")
    duplicates = sorted({f for f in fields if fields.count(f) > 1})
    if duplicates:
        raise PCDError(f"{path}: FIELDS names {', '.join(duplicates)} more than once")

    def integers(key, default=None):
        texts = values.get(key, default)
        try:
            return [int(t) for t in texts]
        except ValueError:
            raise PCDError(f"{path}: header {key} must be integers, got {' '.join(texts)}") from None

    sizes = integers("SIZE")
    counts = integers("COUNT", ["1"] * n)
    width, height = integers("WIDTH")[0], integers("HEIGHT")[0]
    if width < 1 or height < 1:
        raise PCDError(f"{path}: header WIDTH {width} x HEIGHT {height}: both must be >= 1")
    points = integers("POINTS", [str(width * height)])[0]
    types = [t.upper() for t in values["TYPE"]]
    for key, lst in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(lst) != n:
            raise PCDError(f"{path}: {key} has {len(lst)} entries but FIELDS has {n}")
    for f, t, s, c in zip(fields, types, sizes, counts):
        if (t, s) not in _TYPES:
            raise PCDError(f"{path}: field {f!r} has unsupported TYPE {t} SIZE {s}")
        if c < 1:
            raise PCDError(f"{path}: field {f!r} has COUNT {c}")
    for axis in "xyz":
        if axis not in fields:
            raise PCDError(f"{path}: FIELDS {fields} lack {axis!r}")
    if points != width * height:
        raise PCDError(f"{path}: POINTS {points} != WIDTH {width} x HEIGHT {height}")
    data = values["DATA"][0].lower()
    if data not in _DATA_KINDS:
        raise PCDError(f"{path}: unsupported DATA {data!r} (expected one of {_DATA_KINDS})")
    try:
        viewpoint = tuple(float(v) for v in values.get("VIEWPOINT", [0, 0, 0, 1, 0, 0, 0]))
    except ValueError:
        viewpoint = ()
    if len(viewpoint) != 7 or not all(np.isfinite(viewpoint)):
        raise PCDError(f"{path}: header VIEWPOINT must be 7 numbers (tx ty tz qw qx qy qz), got "
                       f"{' '.join(values['VIEWPOINT']) or 'none'}")
    from .io import max_image_pixels

    if points > max_image_pixels():
        raise PCDError(f"{path}: WIDTH {width} x HEIGHT {height} is more than the limit of {max_image_pixels():,} "
                       "points per frame (MSM_MAX_IMAGE_PIXELS)")
    return PCDHeader(fields, sizes, types, counts, width, height, points, data, viewpoint)


def read_pcd_header(path: str) -> PCDHeader:
    """Read and check only the header of ``path``."""
    with open(path, "rb") as fh:
        return _parse_header(str(path), fh)


def _dtype(h: PCDHeader) -> np.dtype:
    return np.dtype([(f, _TYPES[(t, s)], (c,)) for f, t, s, c in zip(h.fields, h.types, h.sizes, h.counts)])


def _read_ascii(path: str, body: bytes, h: PCDHeader) -> dict:
    rows = body.decode("ascii", errors="replace").split("\n")
    tokens = [r.split() for r in rows if r.strip()]
    width = sum(h.counts)
    if len(tokens) < h.points:
        raise PCDError(f"{path}: ascii DATA has {len(tokens)} rows, header says POINTS {h.points}")
    tokens = tokens[: h.points]
    if any(len(t) != width for t in tokens):
        raise PCDError(f"{path}: ascii DATA rows must have {width} values (FIELDS x COUNT)")
    table = np.array(tokens, dtype=object)
    out, col = {}, 0
    for f, t, s, c in zip(h.fields, h.types, h.sizes, h.counts):
        block = table[:, col:col + c]
        col += c
        if f in ("rgb", "rgba") and t == "F":
            # PCL writes packed colours in ascii as the uint32 of their bits.
            flat = block.ravel()
            ints = np.array([int(v) if v.lstrip("-").isdigit() else
                             int(np.float32(float(v)).view(np.uint32)) for v in flat], dtype=np.uint32)
            out[f] = ints.view(np.float32).reshape(-1, c)
        else:
            out[f] = block.astype(np.float64).astype(_TYPES[(t, s)]).reshape(-1, c)
    return out


def read_pcd(path: str) -> PointCloud:
    """Read an organised .pcd file.

    Returns a PointCloud with xyz (H, W, 3) float32 (NaN kept where the sensor had no
    reading) and rgb (H, W, 3) uint8 RGB when the file has an rgb or rgba field.
    Raises PCDError naming the file and field for anything it cannot read.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"PCD file not found: {path}")
    with open(path, "rb") as fh:
        h = _parse_header(path, fh)
        body = fh.read()
    dt = _dtype(h)
    if h.data == "ascii":
        cols = _read_ascii(path, body, h)
    elif h.data == "binary":
        need = dt.itemsize * h.points
        if len(body) < need:
            raise PCDError(f"{path}: binary DATA has {len(body)} bytes, needs {need}")
        rec = np.frombuffer(body[:need], dtype=dt)
        cols = {f: rec[f].reshape(h.points, -1) for f in h.fields}
    else:
        if len(body) < 8:
            raise PCDError(f"{path}: binary_compressed DATA lacks its size words")
        csize, usize = struct.unpack("<II", body[:8])
        if usize != dt.itemsize * h.points:
            raise PCDError(f"{path}: binary_compressed uncompressed size {usize} != {dt.itemsize * h.points}")
        if len(body) < 8 + csize:
            raise PCDError(f"{path}: binary_compressed DATA truncated ({len(body) - 8} < {csize} bytes)")
        try:
            raw = lzf_decompress(body[8:8 + csize], usize)
        except PCDError as e:
            raise PCDError(f"{path}: {e}") from None
        cols, off = {}, 0
        for f, t, s, c in zip(h.fields, h.types, h.sizes, h.counts):  # field-major layout
            nbytes = s * c * h.points
            cols[f] = np.frombuffer(raw[off:off + nbytes], dtype=_TYPES[(t, s)]).reshape(h.points, c)
            off += nbytes
    xyz = np.stack([cols[a][:, 0] for a in "xyz"], axis=-1).astype(np.float32).reshape(h.height, h.width, 3)
    rgb = None
    key = "rgb" if "rgb" in cols else ("rgba" if "rgba" in cols else None)
    if key is not None:
        packed = np.ascontiguousarray(cols[key][:, 0])
        if packed.dtype.itemsize != 4:
            raise PCDError(f"{path}: field {key!r} must be 4 bytes, got {packed.dtype.itemsize}")
        bits = packed.view(np.uint32)
        rgb = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=-1).astype(np.uint8)
        rgb = rgb.reshape(h.height, h.width, 3)
    return PointCloud(xyz=xyz, rgb=rgb, header=h)


def read_pcd_xyz(path: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """(xyz (H, W, 3) float32 metres with 0 where a point is invalid (NaN / inf), rgb (H, W, 3)
    uint8 RGB or None) of an organised .pcd. An unorganised cloud (HEIGHT 1: a list of points,
    not an image) raises PCDError, as a model needs one point per pixel."""
    cloud = read_pcd(path)
    h = cloud.header
    if h.height == 1 and h.width > 1:
        raise PCDError(f"{path}: an unorganised point cloud (WIDTH {h.width} x HEIGHT 1); an organised cloud "
                       "with one point per image pixel (HEIGHT = image rows) is needed, as a depth camera's "
                       "driver saves it")
    from ..structures import clean_xyz

    return clean_xyz(cloud.xyz.astype(np.float32), channel_dim=-1), cloud.rgb


def write_pcd(path: str, xyz: np.ndarray, rgb: Optional[np.ndarray] = None, *, data: str = "binary") -> None:
    """Write an organised cloud (atomically: a failed write leaves no file).

    Args:
        xyz: (H, W, 3) float metres; NaN for invalid points.
        rgb: optional (H, W, 3) uint8 in RGB order, stored as PCL's packed float "rgb" field.
        data: "ascii", "binary" or "binary_compressed".
    """
    if data not in _DATA_KINDS:
        raise ValueError(f"write_pcd: data must be one of {_DATA_KINDS}, got {data!r}")
    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"write_pcd: xyz must be (H, W, 3), got {xyz.shape}")
    hgt, wid = xyz.shape[:2]
    n = hgt * wid
    pts = xyz.reshape(n, 3)
    fields = ["x", "y", "z"]
    packed = None
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (hgt, wid, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"write_pcd: rgb must be (H, W, 3) uint8 matching xyz, got {rgb.shape} {rgb.dtype}")
        c = rgb.reshape(n, 3).astype(np.uint32)
        packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32)
        fields.append("rgb")
    k = len(fields)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {wid}\nHEIGHT {hgt}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\nDATA {data}\n"
    ).encode("ascii")

    def write(fh) -> None:
        fh.write(header)
        if data == "ascii":
            cols = [np.char.mod("%.9g", pts[:, i].astype(np.float64)) for i in range(3)]
            if packed is not None:
                cols.append(packed.astype(np.int64).astype(str))
            lines = [" ".join(r) for r in zip(*cols)]
            fh.write(("\n".join(lines) + "\n").encode("ascii"))
        else:
            cols = [pts[:, i] for i in range(3)]
            if packed is not None:
                cols.append(packed.view(np.float32))
            if data == "binary":
                rec = np.empty(n, dtype=np.dtype([(f, "<f4") for f in fields]))
                for f, col in zip(fields, cols):
                    rec[f] = col
                fh.write(rec.tobytes())
            else:
                raw = b"".join(np.ascontiguousarray(col, dtype="<f4").tobytes() for col in cols)
                comp = lzf_compress(raw)
                fh.write(struct.pack("<II", len(comp), len(raw)))
                fh.write(comp)

    atomic_write(path, write)
