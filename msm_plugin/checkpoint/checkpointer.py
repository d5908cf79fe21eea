"""fvcore's Checkpointer with atomic writes, strict loading, explicit weights_only, clear
errors for unreadable files, and a resume that skips an unreadable last checkpoint."""
import logging
import os
import pickle
import re
from typing import Any, Dict, List, Mapping, Optional

import torch
from fvcore.common.checkpoint import Checkpointer as _FvcoreCheckpointer
from fvcore.common.checkpoint import _IncompatibleKeys
from torch import nn

from ..utils import comm
from ..utils.errors import UserFacingError
from .atomic import atomic_write
from .convert import CheckpointMismatchError, convert_checkpoint, rename_to_ours
from .fitting_config import config_hint

__all__ = [
    "Checkpointer",
    "CheckpointReadError",
    "CheckpointStateError",
    "UnsafeCheckpointError",
    "list_checkpoints",
    "load_checkpoint_file",
    "MODEL_ZOO_PREFIX",
    "resolve_model_zoo_path",
]

# what PeriodicCheckpointer writes: <prefix>_<iteration:07d>.pth and <prefix>_final.pth
_CHECKPOINT_NAME = re.compile(r"^.+_(\d{7}|final)\.pth$")
_GLOBAL = re.compile(r"(?:unsupported GLOBAL|Unsupported global: GLOBAL) ([\w.]+)")


class CheckpointReadError(UserFacingError, ValueError):
    """A checkpoint file cannot be read: truncated, corrupted, or not a checkpoint."""


class CheckpointStateError(UserFacingError, ValueError):
    """A checkpoint's optimizer (scheduler, ...) state does not fit the run that loads it."""


class UnsafeCheckpointError(CheckpointReadError, pickle.UnpicklingError):
    """A checkpoint holds pickled Python objects that ``weights_only`` loading refuses."""


def _first_line(e: BaseException) -> str:
    text = " ".join(str(e).split("\n\n")[0].split()) or type(e).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _unreadable(filename: str, e: BaseException) -> CheckpointReadError:
    size = os.path.getsize(filename) if os.path.isfile(filename) else 0
    if isinstance(e, (PermissionError, IsADirectoryError)):
        return CheckpointReadError(f"{filename}: cannot be read ({_first_line(e)})")
    reason = "the file is empty" if size == 0 else f"{size} bytes; {type(e).__name__}: {_first_line(e)}"
    return CheckpointReadError(
        f"{filename}: not a readable PyTorch checkpoint ({reason}): the file is truncated or corrupted "
        "(e.g. a copy or a write that was cut short); use another checkpoint or copy it again"
    )


def _refused_pickle(filename: str, e: pickle.UnpicklingError) -> CheckpointReadError:
    found = _GLOBAL.search(str(e))
    if found is None:  # not a forbidden object: the pickle itself is broken
        parts = [p for p in str(e).split("\n\n") if p.strip()]
        return _unreadable(filename, pickle.UnpicklingError(parts[1] if len(parts) > 1 else str(e)))
    return UnsafeCheckpointError(
        f"{filename}: holds a pickled Python object ({found.group(1)}) that weights_only loading refuses, "
        "so nothing was loaded (a checkpoint of tensors never needs one); if you trust the file, load it "
        "with weights_only=False (tools/convert_checkpoint.py --unsafe-pickle)"
    )


# a shipped checkpoint named in a config, wherever the package is installed:
# "model_zoo://NAME.pth" is msm_plugin/model_zoo/NAME.pth
MODEL_ZOO_PREFIX = "model_zoo://"
# msm_plugin/model_zoo (not imported from there: the model zoo's exports use this package)
_MODEL_ZOO_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "model_zoo")


def resolve_model_zoo_path(path: str) -> str:
    """The file a ``model_zoo://NAME`` path names (msm_plugin/model_zoo/NAME); other paths as given."""
    if not path.startswith(MODEL_ZOO_PREFIX):
        return path
    name = path[len(MODEL_ZOO_PREFIX):]
    if not name or os.path.isabs(name) or ".." in name.replace("\\", "/").split("/"):
        raise UserFacingError(f"{path}: name a file of msm_plugin/model_zoo, e.g. model_zoo://real_msmformer_rgbd.pth")
    return os.path.join(_MODEL_ZOO_DIR, name)


def load_checkpoint_file(filename: str, *, weights_only: bool = True) -> Dict[str, Any]:
    """Read a checkpoint file; a plain state_dict comes back as ``{"model": state_dict}``.

    Args:
        filename: a .pth/.pt file (torch.load) or a .pkl pickle (only with weights_only=False).
        weights_only: passed to ``torch.load`` (see ``Checkpointer``).

    Raises:
        FileNotFoundError: no such file.
        CheckpointReadError: the file is truncated, corrupted or not a checkpoint;
            ``UnsafeCheckpointError`` when ``weights_only`` refuses a pickled object.
    """
    filename = resolve_model_zoo_path(filename)
    if "://" not in filename and not os.path.exists(filename):
        raise FileNotFoundError(f"Checkpoint {filename} not found")
    if filename.endswith(".pkl"):
        if weights_only:
            raise UnsafeCheckpointError(
                f"{filename}: .pkl checkpoints are Python pickles; load them only if you "
                "trust the file, with Checkpointer(..., weights_only=False)"
            )
        try:
            with open(filename, "rb") as f:
                data = pickle.load(f, encoding="latin1")
        except Exception as e:  # noqa: BLE001 - whatever a broken pickle raises
            raise _unreadable(filename, e) from e
    else:
        try:
            data = torch.load(filename, map_location="cpu", weights_only=weights_only)
        except pickle.UnpicklingError as e:
            if not weights_only:
                raise _unreadable(filename, e) from e
            raise _refused_pickle(filename, e) from e
        except Exception as e:  # noqa: BLE001 - RuntimeError, OSError, EOFError, KeyError ... from a broken file
            raise _unreadable(filename, e) from e
    if not isinstance(data, dict):
        raise CheckpointReadError(f"{filename}: expected a dict checkpoint, got {type(data).__name__}")
    if "model" in data:
        return data
    for key in ("state_dict", "blobs"):  # other common layouts
        if key in data and isinstance(data[key], dict):
            rest = {k: v for k, v in data.items() if k != key}
            return {"model": data[key], **rest}
    if all(isinstance(k, str) for k in data):  # a plain state_dict
        return {"model": data}
    raise CheckpointReadError(f"{filename}: no 'model' or state_dict found (keys: {list(data)[:10]})")


def list_checkpoints(folder: str) -> List[str]:
    """The checkpoints ``PeriodicCheckpointer`` wrote in ``folder`` (``*_NNNNNNN.pth``,
    ``*_final.pth``), newest first."""
    if not folder or not os.path.isdir(folder):
        return []
    paths = [os.path.join(folder, n) for n in os.listdir(folder) if _CHECKPOINT_NAME.match(n)]
    paths = [p for p in paths if os.path.isfile(p)]
    return sorted(paths, key=lambda p: (os.stat(p).st_mtime_ns, os.path.basename(p)), reverse=True)


class Checkpointer(_FvcoreCheckpointer):
    """Saves and loads the model and any checkpointables (optimizer, trainer, ...).

    Args:
        model: the model; a DDP wrapper is unwrapped.
        save_dir: folder for checkpoints and the ``last_checkpoint`` tag.
        save_to_disk: False disables saving (defaults to: only the main process saves).
        weights_only: passed to ``torch.load``. True (default) refuses pickled Python
            objects other than tensors and containers; set False only for trusted files
            that need it (e.g. pickles of numpy arrays).
        strict: True (default): a checkpoint must fit the model tensor for tensor, or
            ``CheckpointMismatchError`` lists what does not and nothing is loaded (a file
            converted with ``--backbone-only`` fits when its backbone does). False loads
            the tensors that fit and leaves the rest at initialisation (fine-tuning with a
            new head), with a warning.
        checkpointables: objects with ``state_dict()``/``load_state_dict()``, saved by name.
    """

    def __init__(
        self,
        model: nn.Module,
        save_dir: str = "",
        *,
        save_to_disk: bool = None,
        weights_only: bool = True,
        strict: bool = True,
        **checkpointables: Any,
    ):
        if save_to_disk is None:
            save_to_disk = comm.is_main_process()
        super().__init__(model, save_dir, save_to_disk=save_to_disk, **checkpointables)
        self.weights_only = weights_only
        self.strict = strict
        self._backbone_only = False
        self.logger = logging.getLogger(__name__)

    def save(self, name: str, **kwargs: Any) -> None:
        """Write ``<save_dir>/<name>.pth`` atomically, then tag it as the last checkpoint.

        Args:
            name: file name without extension.
            kwargs: extra data stored in the checkpoint (e.g. ``iteration``).

        Raises:
            NoSpaceLeftError: the disk is full; the previous checkpoints are unchanged.
        """
        if not self.save_dir or not self.save_to_disk:
            return
        data: Dict[str, Any] = {"model": self.model.state_dict()}
        for key, obj in self.checkpointables.items():
            data[key] = obj.state_dict()
        data.update(kwargs)
        os.makedirs(self.save_dir, exist_ok=True)
        basename = f"{name}.pth"
        save_file = os.path.join(self.save_dir, basename)
        self.logger.info(f"Saving checkpoint to {save_file}")
        atomic_write(save_file, lambda f: torch.save(data, f), if_no_space=self._if_no_space())
        self.tag_last_checkpoint(basename)

    def _if_no_space(self) -> str:
        if self.has_checkpoint():
            return (f"the last checkpoint, {self.get_checkpoint_file()}, is intact: free some space "
                    "(or move the output folder), then resume from it with --resume")
        return "no checkpoint of this run was written yet: free some space or use another output folder"

    def load(
        self, path: str, checkpointables: Optional[List[str]] = None, *, backbone_only: bool = False
    ) -> Dict[str, Any]:
        """Load ``path`` (a file or URL; "" loads nothing). Returns the unconsumed extra data.

        ``backbone_only`` takes only the model's ``backbone.*`` tensors from it (strictly)
        and leaves the rest of the model at initialisation.
        """
        if not path:
            self.logger.info("No checkpoint given: the model keeps its initialisation")
            return {}
        path = resolve_model_zoo_path(path)
        if "://" not in path and not os.path.isfile(path):
            raise FileNotFoundError(f"Checkpoint {path} not found")
        self.logger.info(f"[Checkpointer] Loading from {path} ...")
        self._loading = path
        self._backbone_only = backbone_only
        try:
            checkpoint = self._load_file(path if "://" not in path else self.path_manager.get_local_path(path))
            incompatible = self._load_model(checkpoint)
            if incompatible is not None:
                self._log_incompatible_keys(incompatible)
            for key in self.checkpointables if checkpointables is None else checkpointables:
                if key in checkpoint:
                    self.logger.info(f"Loading {key} from {path} ...")
                    self._load_checkpointable(path, key, checkpoint.pop(key))
            return checkpoint  # the extra data, e.g. "iteration"
        finally:
            self._backbone_only = False

    def _load_checkpointable(self, path: str, key: str, state: Any) -> None:
        obj = self.checkpointables[key]

        def refuse(reason: str, cause: Optional[BaseException] = None) -> None:
            raise CheckpointStateError(
                f"{path}: its {key!r} state does not fit this run's {type(obj).__name__} ({reason}), e.g. after "
                "switching the optimizer class: resume with the config that wrote the checkpoint, or start from "
                "its weights in a new train.output_dir (--weights FILE.pth without --resume)"
            ) from cause

        if isinstance(obj, torch.optim.Optimizer) and isinstance(state, Mapping):
            # torch loads another optimizer's groups silently and fails at the first step
            for group in state.get("param_groups", []):
                missing = sorted(set(obj.defaults) - set(group))
                if missing:
                    refuse(f"its parameter groups lack {', '.join(missing)}")
        try:
            obj.load_state_dict(state)
        except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as e:
            refuse(f"{type(e).__name__}: {_first_line(e)}", e)

    def resume_or_load(self, path: str, *, resume: bool = True, backbone_only: bool = False) -> Dict[str, Any]:
        """With ``resume``: load the checkpoint that ``last_checkpoint`` names in ``save_dir``
        with every checkpointable. An unreadable one (cut short by a kill or a full disk) is
        named in the log and the newest readable checkpoint there is used instead; so is the
        newest one when ``last_checkpoint`` is missing, empty or names a deleted file. A
        folder that holds checkpoints never restarts from scratch: when none of them can be
        read, ``CheckpointReadError`` says so. Without ``resume``, or with no checkpoint in
        ``save_dir``, load the model from ``path`` (``backbone_only``: see ``load``)."""
        found = list_checkpoints(self.save_dir) if resume and self.save_dir else []
        if not resume or not (found or self.has_checkpoint()):
            return self.load(path, checkpointables=[], backbone_only=backbone_only)
        if self.has_checkpoint():
            last = self.get_checkpoint_file()
        else:
            last = found[0]
            self.logger.warning(
                f"{os.path.join(self.save_dir, 'last_checkpoint')} {self._tag_problem()}: resuming from the "
                f"newest checkpoint in {self.save_dir}, {os.path.basename(last)}"
            )
        others = [p for p in found if os.path.abspath(p) != os.path.abspath(last)]
        broken = []
        for candidate in [last, *others]:
            try:
                extra = self.load(candidate)
            except CheckpointReadError as e:
                self.logger.warning(f"Cannot resume from {e.headline()}")
                broken.append(candidate)
                continue
            if broken:
                self.logger.warning(
                    f"Resumed from {candidate}, the newest intact checkpoint in {self.save_dir}, "
                    f"instead of the unreadable {', '.join(broken)}"
                )
            return extra
        raise CheckpointReadError(
            f"Cannot resume: no intact checkpoint in {self.save_dir} ({', '.join(broken)} cannot be read, "
            "see above); restore a copy, or remove them to train from the start"
        )

    def _tag_problem(self) -> str:
        tag = os.path.join(self.save_dir, "last_checkpoint")
        if not os.path.isfile(tag):
            return "is missing"
        with open(tag) as f:
            named = f.read().strip()
        return f"names {named}, which does not exist" if named else "is empty"

    def tag_last_checkpoint(self, last_filename_basename: str) -> None:
        path = os.path.join(self.save_dir, "last_checkpoint")
        atomic_write(path, lambda f: f.write(last_filename_basename.encode()), if_no_space=self._if_no_space())

    def has_checkpoint(self) -> bool:
        """Whether ``last_checkpoint`` names a file that exists."""
        last = self.get_checkpoint_file()
        return bool(last) and os.path.isfile(last)

    def _load_file(self, filename: str) -> Dict[str, Any]:
        """Read a checkpoint; a plain state_dict comes back as ``{"model": state_dict}``."""
        return load_checkpoint_file(filename, weights_only=self.weights_only)

    def _load_model(self, checkpoint: Dict[str, Any]):
        """Load ``checkpoint["model"]``, strictly unless ``strict=False``. The authors'
        published layouts (MSMFormer's ``pretrained_backbone.*``, UCN's ``fcn.*``) are
        converted on the fly. A mismatch raises ``CheckpointMismatchError`` naming the config
        that may describe the checkpoint (``fitting_config.config_hint``: named, never loaded);
        nothing is loaded then."""
        source = getattr(self, "_loading", "")
        meta = checkpoint.get("__meta__")
        if not self.strict:
            return self._load_model_non_strict(checkpoint, source)
        # a file converted with --backbone-only says so: its backbone must fit, the rest stays
        backbone_only = self._backbone_only or (isinstance(meta, Mapping) and bool(meta.get("backbone_only")))
        try:
            conversion = convert_checkpoint(checkpoint["model"], self.model, backbone_only=backbone_only, source=source)
        except CheckpointMismatchError as e:
            hint = config_hint(source, meta)  # named only: never loads or builds a config it finds
            if hint:
                e.add_hint(hint)
            raise
        checkpoint.pop("model")
        if conversion.layout != "ours":
            self.logger.info(
                f"Converting the published {conversion.layout!r} checkpoint {source} on the fly "
                f"({len(conversion.state_dict)} tensors, strict)"
            )
            self._drop_published_state(checkpoint)
        if conversion.left_at_init:
            self.logger.info(
                f"{source}: backbone only ({len(conversion.state_dict)} tensors); "
                f"{len(conversion.left_at_init)} other model tensors stay at initialisation"
            )
        self.model.load_state_dict(conversion.state_dict, strict=not conversion.left_at_init)
        return _IncompatibleKeys(missing_keys=[], unexpected_keys=[], incorrect_shapes=[])

    def _drop_published_state(self, checkpoint: Dict[str, Any]) -> None:
        # their optimizer/scheduler state belongs to another model: never restored
        for key in [k for k in checkpoint if k in self.checkpointables]:
            self.logger.info(f"Not loading {key!r} from the published checkpoint")
            checkpoint.pop(key)

    def _load_model_non_strict(self, checkpoint: Dict[str, Any], source: str):
        layout, checkpoint["model"] = rename_to_ours(checkpoint["model"])
        if layout != "ours":
            self._drop_published_state(checkpoint)
        return super()._load_model(checkpoint)  # fvcore: skips other shapes, loads the rest

    def _log_incompatible_keys(self, incompatible: _IncompatibleKeys) -> None:
        shapes, unexpected = incompatible.incorrect_shapes, incompatible.unexpected_keys
        reshaped = {k for k, _, _ in shapes}  # fvcore drops them before loading: not "missing" too
        missing = [k for k in incompatible.missing_keys if k not in reshaped]
        if not (shapes or missing or unexpected):
            return
        source = getattr(self, "_loading", "")
        self.logger.warning(
            f"Loaded {source} non-strictly: {len(shapes)} tensors of another shape and {len(missing)} "
            f"missing ones stay at initialisation, {len(unexpected)} unexpected ones are not used"
        )
        lines = [f"  shape {k}: {tuple(a)} in the checkpoint vs {tuple(b)} in the model" for k, a, b in shapes]
        lines += [f"  missing {k}" for k in missing] + [f"  unexpected {k}" for k in unexpected]
        self.logger.info("Not loaded:\n" + "\n".join(lines))
