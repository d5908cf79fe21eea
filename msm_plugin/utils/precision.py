"""Numeric precision: "fp32", "bf16" or "auto", and whether this machine's bf16 is native.

bfloat16 arithmetic is correct on every CPU: where the CPU has no bf16 instructions torch
emulates it, slowly. "auto" picks bf16 only where it is native:
  - CPU: AMX-BF16 (Intel Sapphire Rapids and later) or AVX512-BF16 (Intel Cooper Lake,
    AMD Zen 4 and later), as ``torch.cpu.get_capabilities()`` reports them (torch >= 2.3;
    older builds: the kernel's ``/proc/cpuinfo`` flags). ``torch.backends.cpu.
    get_cpu_capability()`` says only "AVX512" on both kinds, so it is not used.
  - CUDA: ``torch.cuda.is_bf16_supported()`` (Ampere and later).
``MSM_BF16_NATIVE=0|1`` overrides the CPU detection (tests simulate either kind of CPU with it).
"""
import contextlib
import logging
import os
from dataclasses import dataclass
from typing import Dict, Optional, Union

import torch

from .errors import UserInputError

__all__ = [
    "PRECISIONS",
    "Bf16Support",
    "ResolvedPrecision",
    "autocast_dtype",
    "bf16_support",
    "check_precision",
    "describe_cpu",
    "precision_autocast",
    "resolve_precision",
    "resolve_train_amp",
]

logger = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16", "auto")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
_CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
_warned: set = set()


@dataclass(frozen=True)
class Bf16Support:
    """native: the device computes bf16 in hardware; detail: how that was found (one line)."""

    native: bool
    detail: str


@dataclass(frozen=True)
class ResolvedPrecision:
    """What a "precision" setting became on one device.

    name: "fp32", "bf16" (or "fp16", CUDA training only); requested: the setting ("fp32", "bf16" or "auto"); reason: one
    line for logs and env.txt; native: whether the device's bf16 is native.
    """

    name: str
    requested: str
    reason: str
    native: bool

    @property
    def dtype(self) -> torch.dtype:
        return DTYPES[self.name]

    @property
    def is_bf16(self) -> bool:
        return self.name == "bf16"


def _cpuinfo_flags() -> Optional[set]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        return None
    return None


def _cpu_bf16() -> Bf16Support:
    """This CPU's bf16 flags, as torch reports them (the kernel's where torch cannot)."""
    caps = None
    get_caps = getattr(getattr(torch, "cpu", None), "get_capabilities", None)
    if callable(get_caps):
        try:
            caps = get_caps()
        except Exception:  # noqa: BLE001 - an odd build: fall back to the kernel's flags
            caps = None
    if caps is not None and hasattr(caps, "get"):  # a dict-like (mappingproxy in torch 2.13)
        name = caps.get("cpu_name") or "this CPU"
        found = [flag for flag in _CPU_BF16_FLAGS if caps.get(flag)]
        source = "torch.cpu.get_capabilities()"
    else:
        flags = _cpuinfo_flags()
        if flags is None:
            return Bf16Support(False, "no CPU feature list (torch.cpu.get_capabilities or /proc/cpuinfo)")
        name = "this CPU"
        found = [flag for flag in _CPU_BF16_FLAGS if flag in flags]
        source = "/proc/cpuinfo"
    if found:
        return Bf16Support(True, f"{name} has {' and '.join(found)} ({source})")
    return Bf16Support(False, f"{name} has neither amx_bf16 nor avx512_bf16 ({source})")


_CACHE: Dict[str, Bf16Support] = {}


def bf16_support(device: Union[str, torch.device] = "cpu") -> Bf16Support:
    """Whether ``device`` computes bfloat16 natively (detected once per device; the CPU
    override ``MSM_BF16_NATIVE`` is read on every call)."""
    device = torch.device(device)
    if device.type == "cpu":
        forced = os.environ.get("MSM_BF16_NATIVE", "").strip()
        if forced in ("0", "1"):
            return Bf16Support(forced == "1", f"MSM_BF16_NATIVE={forced}")
        if "cpu" not in _CACHE:
            _CACHE["cpu"] = _cpu_bf16()
        return _CACHE["cpu"]
    if device.type != "cuda":
        return Bf16Support(False, f"bf16 support of a {device.type!r} device is not detected")
    key = str(device)
    if key not in _CACHE:
        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        name = torch.cuda.get_device_name(device) if torch.cuda.is_available() else "no CUDA device"
        _CACHE[key] = Bf16Support(ok, f"{name}: torch.cuda.is_bf16_supported() = {ok}")
    return _CACHE[key]


def check_precision(precision: str, where: str = "precision") -> str:
    """``precision`` if it is one of ``PRECISIONS``, else a UserInputError naming ``where``."""
    if precision not in PRECISIONS:
        raise UserInputError(f"{where}={precision!r}: expected one of {', '.join(PRECISIONS)}")
    return precision


def resolve_precision(
    precision: str, device: Union[str, torch.device] = "cpu", *, where: str = "precision", warn: bool = True
) -> ResolvedPrecision:
    """"fp32" | "bf16" | "auto" on ``device`` -> what runs, and why.

    "auto" is bf16 where the device's bf16 is native, fp32 elsewhere. An explicit "bf16"
    without native support runs (emulated, correct) and logs a one-line warning, once per
    device. ``where`` names the setting in the error for a bad value.
    """
    check_precision(precision, where)
    device = torch.device(device)
    support = bf16_support(device)
    if precision == "fp32":
        return ResolvedPrecision("fp32", precision, "fp32 as requested", support.native)
    if precision == "auto":
        if support.native:
            return ResolvedPrecision("bf16", precision, f"auto: native bf16 ({support.detail})", True)
        return ResolvedPrecision("fp32", precision, f"auto: no native bf16 ({support.detail})", False)
    if support.native:
        return ResolvedPrecision("bf16", precision, f"bf16 as requested ({support.detail})", True)
    if warn and str(device) not in _warned:
        _warned.add(str(device))
        logger.warning(f"{where}=bf16 on {device}, which has no native bf16 ({support.detail}): it runs "
                       "emulated, correct but several times slower than fp32; use fp32 or auto here")
    return ResolvedPrecision("bf16", precision, f"bf16 as requested, emulated ({support.detail})", False)


def autocast_dtype(device_type: str) -> Optional[torch.dtype]:
    """The dtype ``torch.autocast`` is running for ``device_type`` now, or None when it is off."""
    try:
        enabled = torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4: no device argument
        enabled = torch.is_autocast_cpu_enabled() if device_type == "cpu" else torch.is_autocast_enabled()
    if not enabled:
        return None
    if hasattr(torch, "get_autocast_dtype"):
        return torch.get_autocast_dtype(device_type)
    return torch.get_autocast_cpu_dtype() if device_type == "cpu" else torch.get_autocast_gpu_dtype()


def precision_autocast(resolved: ResolvedPrecision, device_type: str):
    """``torch.autocast(device_type, bfloat16)`` for bf16, a no-op context for fp32 (fp32
    code runs exactly as without it)."""
    if resolved.is_bf16:
        return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


TRAIN_AMPS = ("fp32", "bf16", "fp16", "auto")


def resolve_train_amp(amp, device: Union[str, torch.device] = "cpu") -> ResolvedPrecision:
    """``train.amp`` -> the precision training runs in, and why.

    amp: "fp32" (no autocast), "bf16" (bfloat16 autocast), "fp16" (float16 autocast with a
    GradScaler, CUDA only), "auto" (bf16 where the device's bf16 is native, else fp32), or
    the older ``dict(enabled=bool)``: True is fp16 on CUDA and bf16 elsewhere. Only the
    forward runs under autocast; the losses, the matcher and the optimizer stay float32.
    """
    device = torch.device(device)
    if isinstance(amp, bool) or amp is None:
        amp = {"enabled": bool(amp)}
    if hasattr(amp, "get") and not isinstance(amp, str):
        if not amp.get("enabled", False):
            return ResolvedPrecision("fp32", "fp32", "train.amp.enabled=False", bf16_support(device).native)
        amp = "fp16" if device.type == "cuda" else "bf16"
    if amp not in TRAIN_AMPS:
        raise UserInputError(f"train.amp={amp!r}: expected one of {', '.join(TRAIN_AMPS)}")
    if amp == "fp16":
        if device.type != "cuda":
            raise UserInputError(f"train.amp=fp16 needs a CUDA device (train.device is {device}); use bf16 or auto")
        return ResolvedPrecision("fp16", amp, "fp16 autocast with a GradScaler, as requested", False)
    return resolve_precision(amp, device, where="train.amp")


def describe_cpu() -> str:
    """One line for benchmark tables: the CPU's name, its cores, torch, and whether its bf16
    is native."""
    import platform

    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), name)
    except OSError:
        pass
    support = bf16_support("cpu")
    native = "bf16 native" if support.native else "bf16 NOT native (emulated: slow)"
    return f"CPU: {name}, {os.cpu_count()} logical cores, torch {torch.__version__}; {native}: {support.detail}"
