"""What an exported .onnx file says about itself: a typed, versioned schema of plain values.

An .onnx file may come from anyone, so its metadata is data: JSON numbers, strings, lists and
keyword dicts, checked field by field, from which only this package's own test-time stages
(``TableRefiner``, ``EdgeRefiner``, ``ZoomInRefiner``'s paste rule) are built, with keyword
values checked against their constructors' parameters and types. Nothing is imported by name
and nothing is called that the file names. A file that does not fit is one ``UserInputError``
naming the file and the field.
"""
import inspect
import json
import math
import os
import typing
from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional, Tuple

from msm_plugin.utils.errors import UserInputError

__all__ = ["METADATA_KEY", "SCHEMA_VERSION", "GRAPH_KINDS", "INPUT_NAMES", "OUTPUT_NAMES", "STAGES", "OnnxMetadata",
           "stage_settings", "zoom_in_graph_name"]

METADATA_KEY = "msm_plugin"  # the key of the file's metadata_props entry
# 1: the first layout (test-time stages as config specs, with "_target_"s), never loaded again
SCHEMA_VERSION = 2
GRAPH_KINDS = ("first_stage", "zoom_in")  # run on the frame / on a crop of each first-stage object
INPUT_NAMES = {"rgbd": ("image", "xyz"), "rgb": ("image",)}
OUTPUT_NAMES = ("pred_logits", "pred_masks")
STAGES = ("table_refiner", "edge_refiner", "final_edge_refiner")  # the TestTimeWrapper's, in order
# the zoom-in graph's file name inside the "zoom_in" entry; its other keys are the paste rule
ZOOM_IN_GRAPH_KEY = "onnx"
_REEXPORT = "re-export it with tools/export_onnx.py"


class _FieldError(Exception):
    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field, self.problem = field, problem


def _stage_class(name: str) -> type:
    """The one class each stage entry may build (never a name read from the file)."""
    from msm_plugin.modeling.test_time import EdgeRefiner, TableRefiner
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    return {"table_refiner": TableRefiner, "edge_refiner": EdgeRefiner, "final_edge_refiner": EdgeRefiner,
            "zoom_in": ZoomInRefiner}[name]


_NOT_SETTINGS = ("self", "first_stage", "second_stage")  # ZoomInRefiner's two networks are the graphs


def _parameters(cls: type) -> Dict[str, Any]:
    """{keyword parameter: type hint} of ``cls``'s constructor, its networks left out."""
    hints = typing.get_type_hints(cls.__init__)
    return {name: hints.get(name, type(p.default)) for name, p in inspect.signature(cls.__init__).parameters.items()
            if name not in _NOT_SETTINGS and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}


def _typed(value: Any, hint: Any, field: str) -> Any:
    """``value`` as the plain type ``hint`` names (bool, int, float, Optional of one of them)."""
    if typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(hint)):
            return None
        hint = args[0] if len(args) == 1 else None
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _FieldError(field, f"{value!r} must be true or false")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _FieldError(field, f"{value!r} must be an integer")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise _FieldError(field, f"{value!r} must be a finite number")
    raise _FieldError(field, "is not a setting an .onnx file carries")


def _stage_kwargs(value: Any, field: str) -> Dict[str, Any]:
    """The checked keyword values of stage ``field`` (a plain dict), tried on its class."""
    cls = _stage_class(field)
    if not isinstance(value, dict):
        raise _FieldError(field, f"must be null or an object of {cls.__name__}'s keyword values, got {_kind(value)}")
    params = _parameters(cls)
    kwargs = {}
    for key, v in value.items():
        if key not in params:
            raise _FieldError(f"{field}.{key}", f"is not a parameter of {cls.__name__} (it takes {', '.join(params)})")
        kwargs[key] = _typed(v, params[key], f"{field}.{key}")
    if field == "zoom_in":
        from msm_plugin.inference import INPUT_SIZE_RANGE

        lo, hi = INPUT_SIZE_RANGE
        crop = kwargs.get("crop_size", inspect.signature(cls).parameters["crop_size"].default)
        if not lo <= crop <= hi:
            raise _FieldError(f"{field}.crop_size", f"{crop} must be between {lo} and {hi} pixels")
    try:  # the constructor's own range checks, on stand-in networks
        if field == "zoom_in":
            from torch import nn

            cls(first_stage=nn.Identity(), second_stage=nn.Identity(), **kwargs)
        else:
            cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise _FieldError(field, str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    return kwargs


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number" if isinstance(value, (int, float)) else type(value).__name__)


def _integer(value: Any, field: str, lo: int, hi: Optional[int] = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        bound = f">= {lo}" if hi is None else f"between {lo} and {hi}"
        raise _FieldError(field, f"{value!r} must be an integer {bound}")
    return value


def _fraction(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:  # NaN fails too
        raise _FieldError(field, f"{value!r} must be a number in [0, 1]")
    return float(value)


def _three(value: Any, field: str, *, positive: bool) -> Tuple[float, float, float]:
    ok = isinstance(value, list) and len(value) == 3 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 or not positive)
        for v in value)
    if not ok:
        raise _FieldError(field, f"{value!r} must be 3 finite numbers (one per colour channel)"
                                 + (", each > 0" if positive else ""))
    return tuple(float(v) for v in value)


def _size(value: Any, field: str, lo: int, hi: int) -> Optional[Tuple[int, int]]:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi for v in value)):
        raise _FieldError(field, f"{value!r} must be null or [height, width], integers between {lo} and {hi}")
    return int(value[0]), int(value[1])


def zoom_in_graph_name(onnx_file: str) -> str:
    """The file name of the zoom-in graph written beside ``onnx_file``: m.onnx -> m.zoom_in.onnx."""
    base = os.path.basename(onnx_file)
    stem = base[:-len(".onnx")] if base.lower().endswith(".onnx") else base
    return f"{stem}.zoom_in.onnx"


def _graph_name(value: Any, field: str) -> str:
    if not (isinstance(value, str) and value.lower().endswith(".onnx") and value == os.path.basename(value)
            and "\\" not in value and "\0" not in value and not value.startswith(".")):
        raise _FieldError(field, f"{value!r} must be the file name of an .onnx beside this one (no folder)")
    return value


@dataclass(frozen=True)
class OnnxMetadata:
    """The settings an exported graph carries (``METADATA_KEY``, JSON), all plain values.

    graph: "first_stage" (run on the frame) or "zoom_in" (run on a crop of each first-stage
    object); input_format "rgbd" | "rgb"; pixel_mean, pixel_std: 3 numbers (std > 0);
    size_divisibility; score_threshold in [0, 1], topk >= 1, overlap_threshold in [0, 1],
    num_queries: the post-processing's; fixed_size: (Hp, Wp) every input must have, or None
    (free height and width); input_size: (h, w) the frames are resized to, or None.
    First stage only: table_refiner, edge_refiner, final_edge_refiner: keyword values of a
    TableRefiner / EdgeRefiner, or None; zoom_in: None, or the pipeline's zoom-in: ``{"onnx":
    the zoom-in graph's file name beside this file, **ZoomInRefiner keyword values}`` (its
    paste rule: crop_size, keep_unrefined, min_inside, ...).
    """

    graph: str
    input_format: str
    pixel_mean: Tuple[float, float, float]
    pixel_std: Tuple[float, float, float]
    size_divisibility: int
    score_threshold: float
    topk: int
    overlap_threshold: float
    num_queries: int
    fixed_size: Optional[Tuple[int, int]] = None
    input_size: Optional[Tuple[int, int]] = None
    table_refiner: Optional[Dict[str, Any]] = None
    edge_refiner: Optional[Dict[str, Any]] = None
    final_edge_refiner: Optional[Dict[str, Any]] = None
    zoom_in: Optional[Dict[str, Any]] = None
    schema_version: int = SCHEMA_VERSION

    @property
    def input_names(self) -> Tuple[str, ...]:
        return INPUT_NAMES[self.input_format]

    @property
    def output_names(self) -> Tuple[str, ...]:
        return OUTPUT_NAMES

    # ------------------------------------------------------------ reading
    @classmethod
    def from_json(cls, text: str, source: str) -> "OnnxMetadata":
        """Parse and check the metadata of ``source`` (the .onnx path, for the messages)."""
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
            raise UserInputError(f"{source}: its {METADATA_KEY!r} metadata is not valid JSON "
                                 f"({str(e).splitlines()[0] if str(e) else type(e).__name__}): {_REEXPORT}") from None
        return cls.from_dict(data, source)

    @classmethod
    def from_dict(cls, data: Any, source: str) -> "OnnxMetadata":
        """Check the decoded metadata ``data`` field by field (UserInputError naming ``source``
        and the field)."""
        try:
            return cls._parse(data)
        except _FieldError as e:
            raise UserInputError(f"{source}: metadata field {e.field}: {e.problem} ({_REEXPORT})") from None
        except _OldLayout as e:
            raise UserInputError(f"{source}: {e} ({_REEXPORT})") from None

    @classmethod
    def _parse(cls, data: Any) -> "OnnxMetadata":
        if not isinstance(data, dict):
            raise _FieldError("(top level)", f"must be a JSON object, got {_kind(data)}")
        if "schema_version" not in data:
            if "format_version" in data:
                raise _OldLayout(f"metadata of an older export (format_version {data['format_version']!r}, whose "
                                 "test-time stages are named as callables: not loaded)")
            raise _FieldError("schema_version", "is missing")
        version = data["schema_version"]
        if isinstance(version, bool) or version != SCHEMA_VERSION:
            raise _FieldError("schema_version", f"{version!r} is not the one this msm_plugin reads ({SCHEMA_VERSION})")
        names = [f.name for f in cls.__dataclass_fields__.values()]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise _FieldError(unknown[0], f"is not a field of schema {SCHEMA_VERSION} (fields: {', '.join(names)})")
        missing = [n for n in names if n not in data]
        if missing:
            raise _FieldError(missing[0], "is missing")
        from msm_plugin.inference import INPUT_SIZE_RANGE

        d = data
        if d["graph"] not in GRAPH_KINDS:
            raise _FieldError("graph", f"{d['graph']!r} must be one of {', '.join(GRAPH_KINDS)}")
        if d["input_format"] not in INPUT_NAMES:
            raise _FieldError("input_format", f"{d['input_format']!r} must be one of {', '.join(INPUT_NAMES)}")
        div = _integer(d["size_divisibility"], "size_divisibility", 0, 1024)
        fixed = _size(d["fixed_size"], "fixed_size", 1, 2 * INPUT_SIZE_RANGE[1])
        if fixed is not None and div > 1 and (fixed[0] % div or fixed[1] % div):
            raise _FieldError("fixed_size", f"{list(fixed)} must be multiples of size_divisibility {div}")
        stages = {n: None if d[n] is None else _stage_kwargs(d[n], n) for n in STAGES}
        zoom = d["zoom_in"]
        if zoom is not None:
            if not isinstance(zoom, dict):
                raise _FieldError("zoom_in", f"must be null or an object (the zoom-in graph and its paste rule), "
                                             f"got {_kind(zoom)}")
            if ZOOM_IN_GRAPH_KEY not in zoom:
                raise _FieldError(f"zoom_in.{ZOOM_IN_GRAPH_KEY}", "is missing (the zoom-in graph's file name)")
            graph = _graph_name(zoom[ZOOM_IN_GRAPH_KEY], f"zoom_in.{ZOOM_IN_GRAPH_KEY}")
            rule = _stage_kwargs({k: v for k, v in zoom.items() if k != ZOOM_IN_GRAPH_KEY}, "zoom_in")
            zoom = {ZOOM_IN_GRAPH_KEY: graph, **rule}
        stages["zoom_in"] = zoom
        if d["graph"] == "zoom_in":
            extra = [n for n, v in stages.items() if v is not None]
            if extra:
                raise _FieldError(extra[0], "must be null in a zoom-in graph (the first stage's file carries the "
                                            "test-time stages)")
        return cls(
            graph=d["graph"], input_format=d["input_format"],
            pixel_mean=_three(d["pixel_mean"], "pixel_mean", positive=False),
            pixel_std=_three(d["pixel_std"], "pixel_std", positive=True),
            size_divisibility=div,
            score_threshold=_fraction(d["score_threshold"], "score_threshold"),
            topk=_integer(d["topk"], "topk", 1),
            overlap_threshold=_fraction(d["overlap_threshold"], "overlap_threshold"),
            num_queries=_integer(d["num_queries"], "num_queries", 1),
            fixed_size=fixed, input_size=_size(d["input_size"], "input_size", *INPUT_SIZE_RANGE),
            **{n: None if v is None else dict(v) for n, v in stages.items()},
        )

    # ------------------------------------------------------------ writing
    def to_dict(self) -> dict:
        """The JSON-ready dict (lists for tuples), schema_version first."""
        d = asdict(self)
        out = {"schema_version": d.pop("schema_version")}
        out.update({k: list(v) if isinstance(v, tuple) else v for k, v in d.items()})
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    # ------------------------------------------------------------ the stages it describes
    def build_stage(self, name: str):
        """A new TableRefiner / EdgeRefiner of stage ``name`` (one of ``STAGES``), or None."""
        kwargs = getattr(self, name)
        return None if kwargs is None else _stage_class(name)(**kwargs)

    @property
    def zoom_in_graph(self) -> Optional[str]:
        """The zoom-in graph's file name (beside this file), or None when the pipeline has no zoom-in."""
        return None if self.zoom_in is None else self.zoom_in[ZOOM_IN_GRAPH_KEY]

    @property
    def zoom_in_rule(self) -> Optional[Dict[str, Any]]:
        """ZoomInRefiner's keyword values (all but its two networks), or None."""
        return None if self.zoom_in is None else {k: v for k, v in self.zoom_in.items() if k != ZOOM_IN_GRAPH_KEY}


class _OldLayout(Exception):
    pass


def stage_settings(stage: Any, name: str, where: str) -> Optional[Dict[str, Any]]:
    """The keyword values of a built stage (a config's TableRefiner, EdgeRefiner or
    ZoomInRefiner, for ``name`` in ``STAGES`` or "zoom_in"), read from its attributes, for
    the metadata; None stays None. UserInputError naming ``where`` for any other class."""
    if stage is None:
        return None
    cls = _stage_class(name)
    if type(stage) is not cls:
        raise UserInputError(f"{where}: its {name} is a {type(stage).__name__}; an .onnx file carries msm_plugin's "
                             f"{cls.__name__} only")
    try:
        return {p: getattr(stage, p) for p in _parameters(cls)}
    except AttributeError as e:  # a parameter the class keeps under another name: a bug here
        raise RuntimeError(f"{cls.__name__} keeps no attribute of its parameter: {e}") from e
