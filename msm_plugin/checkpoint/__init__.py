"""Checkpointing: atomic, fvcore-based, strict; strict conversion of the published checkpoints."""
from .atomic import NoSpaceLeftError, atomic_write, remove_stale_temporaries
from .checkpointer import (
    Checkpointer,
    CheckpointReadError,
    UnsafeCheckpointError,
    list_checkpoints,
    MODEL_ZOO_PREFIX,
    load_checkpoint_file,
    resolve_model_zoo_path,
)
from .convert import (
    CheckpointMismatchError,
    Conversion,
    convert_checkpoint,
    convert_published_state_dict,
    detect_layout,
    extract_state_dict,
    rename_to_ours,
    save_converted,
)
from .fitting_config import candidate_configs, config_hint

__all__ = [
    "Checkpointer",
    "CheckpointReadError",
    "UnsafeCheckpointError",
    "NoSpaceLeftError",
    "atomic_write",
    "list_checkpoints",
    "load_checkpoint_file",
    "MODEL_ZOO_PREFIX",
    "resolve_model_zoo_path",
    "remove_stale_temporaries",
    "CheckpointMismatchError",
    "Conversion",
    "candidate_configs",
    "config_hint",
    "convert_checkpoint",
    "convert_published_state_dict",
    "detect_layout",
    "extract_state_dict",
    "rename_to_ours",
    "save_converted",
]
