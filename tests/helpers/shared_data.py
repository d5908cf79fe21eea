"""Where ../shared lies (facts about the published model) and helpers for the tests that read
it. Each helper skips the calling test when ../shared is absent, as it is in a user's clone."""
import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Dict, Optional, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"
PARITY = SHARED / "parity"
FRAMES = SHARED / "real_frames"


def load_file_module(path: Path, name: str) -> ModuleType:
    """Import a Python file that is not on sys.path (a tool script, fakeweights.py)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fakeweights() -> ModuleType:
    """../shared/parity/fakeweights.py: deterministic fake tensors for a published key layout."""
    path = PARITY / "fakeweights.py"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return load_file_module(path, "fakeweights")


def published_shapes(keys_name: str, prefix: str = "") -> Dict[str, Tuple[int, ...]]:
    """Shapes of the published tensors under ``prefix`` (prefix stripped), from a .keys file."""
    path = PARITY / keys_name
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    out = {}
    for line in path.read_text().splitlines():
        key, shape, _ = line.split("\t")
        if key.startswith(prefix):
            out[key[len(prefix):]] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return out


def fake_state_dict(keys_name: str, prefix: Optional[str] = None) -> dict:
    """A fake published checkpoint; with ``prefix``, only its tensors under it (prefix stripped),
    which is much faster than faking the whole checkpoint."""
    fw = fakeweights()
    if prefix is None:
        return fw.fake_state_dict(str(PARITY / keys_name))
    rows = [row for row in fw.read_keys(str(PARITY / keys_name)) if row[0].startswith(prefix)]
    return {k[len(prefix):]: fw.fake_tensor(k, shape, dtype) for k, shape, dtype in rows}


def to_our_keys(state: dict) -> dict:
    """The published names are ours but for the backbone prefix."""
    old = "pretrained_backbone."
    return {("backbone." + k[len(old):] if k.startswith(old) else k): v for k, v in state.items()}
