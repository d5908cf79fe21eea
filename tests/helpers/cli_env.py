"""The environment the command-line tests run the tools in: this checkout first on the path,
one OpenMP thread (as the suite runs)."""
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cli_env(**extra: str) -> dict:
    """``extra``: more variables to set (e.g. MSM_BF16_NATIVE="0")."""
    env = dict(os.environ, **extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"
    return env
