"""Seeding and a description of the software/hardware environment."""
import importlib
import os
import platform
import random
import sys
from datetime import datetime
from typing import Optional

import numpy as np
import torch


def seed_all_rng(seed: Optional[int] = None) -> int:
    """Seed Python's, NumPy's and torch's (CPU and CUDA) generators.

    Args:
        seed: the seed; None draws one from the clock, pid and os.urandom.
    Returns:
        The seed used.
    """
    if seed is None:
        seed = (
            os.getpid()
            + int(datetime.now().strftime("%S%f"))
            + int.from_bytes(os.urandom(2), "big")
        ) % (2**31)
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)  # also seeds every CUDA device
    return seed


def _version(module: str) -> str:
    try:
        mod = importlib.import_module(module)
    except Exception:  # noqa: BLE001 - report anything that fails to import as missing
        return "not installed"
    return str(getattr(mod, "__version__", "unknown"))


def _cpu_bf16_line() -> str:
    from .precision import bf16_support

    support = bf16_support("cpu")
    return f"{'native' if support.native else 'not native (emulated)'}: {support.detail}"


def collect_env_info() -> str:
    """A human-readable table of versions and devices, for the log and output folder."""
    rows = [
        ("sys.platform", sys.platform),
        ("platform", platform.platform()),
        ("Python", sys.version.replace("\n", " ")),
        ("numpy", np.__version__),
        ("torch", torch.__version__),
        ("torch path", os.path.dirname(torch.__file__)),
        ("msm_plugin", _version("msm_plugin")),
        ("fvcore", _version("fvcore")),
        ("omegaconf", _version("omegaconf")),
        ("cv2", _version("cv2")),
        ("pycocotools", _version("pycocotools")),
        ("scipy", _version("scipy")),
        ("CPU threads", str(torch.get_num_threads())),
        ("CPU bf16", _cpu_bf16_line()),
        ("CUDA available", str(torch.cuda.is_available())),
    ]
    if torch.cuda.is_available():
        rows.append(("CUDA (torch built with)", str(torch.version.cuda)))
        rows.append(("cuDNN", str(torch.backends.cudnn.version())))
        for i in range(torch.cuda.device_count()):
            p = torch.cuda.get_device_properties(i)
            rows.append((f"GPU {i}", f"{p.name} ({p.total_memory / 2**30:.1f} GiB)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
