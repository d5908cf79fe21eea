"""One training set made of several: the dataset dicts of each part, one after the other."""
from __future__ import annotations

from typing import List, Sequence

from ...utils.errors import UserInputError

__all__ = ["concat_dataset_dicts"]


def concat_dataset_dicts(parts: Sequence[Sequence[dict]]) -> List[dict]:
    """The dicts of ``parts`` in order, each a shallow copy with ``image_id`` renumbered
    0..N-1 (each part numbers its own from 0) and ``dataset_part`` its part's index.

    A config lists the parts as calls, e.g. one ``synthetic_tabletop_dicts`` per camera:
    ``L(concat_dataset_dicts)(parts=[L(synthetic_tabletop_dicts)(...), ...])``.
    """
    if isinstance(parts, dict) or not isinstance(parts, (list, tuple)):
        raise UserInputError(f"concat_dataset_dicts: parts must be a list of lists of dataset dicts, got "
                             f"{type(parts).__name__}")
    out: List[dict] = []
    for k, part in enumerate(parts):
        if isinstance(part, dict) or not isinstance(part, (list, tuple)):
            raise UserInputError(f"concat_dataset_dicts: part {k} must be a list of dataset dicts, got "
                                 f"{type(part).__name__}")
        if not part:
            raise UserInputError(f"concat_dataset_dicts: part {k} is empty")
        for d in part:
            if not isinstance(d, dict):
                raise UserInputError(f"concat_dataset_dicts: part {k} holds a {type(d).__name__}, not a dataset dict")
            out.append({**d, "image_id": len(out), "dataset_part": k})
    return out
