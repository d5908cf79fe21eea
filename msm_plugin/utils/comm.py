"""Distributed helpers that also work in a single process without torch.distributed."""
import os
from typing import Any, Dict, List

import torch
import torch.distributed as dist

_LOCAL_RANK = None  # set by engine.launch; falls back to $LOCAL_RANK (torchrun)


def set_local_rank(local_rank: int) -> None:
    """Record this process' rank on its machine (called by ``launch``)."""
    global _LOCAL_RANK
    _LOCAL_RANK = local_rank


def is_dist_initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def get_world_size() -> int:
    return dist.get_world_size() if is_dist_initialized() else 1


def get_rank() -> int:
    return dist.get_rank() if is_dist_initialized() else 0


def get_local_rank() -> int:
    """Rank of this process on its machine (the CUDA device index it uses)."""
    if not is_dist_initialized():
        return 0
    if _LOCAL_RANK is not None:
        return _LOCAL_RANK
    return int(os.environ.get("LOCAL_RANK", get_rank()))


def is_main_process() -> bool:
    return get_rank() == 0


def synchronize() -> None:
    """Barrier across all processes; a no-op in a single process."""
    if get_world_size() > 1:
        dist.barrier()


def all_gather(obj: Any) -> List[Any]:
    """Gather any picklable object from every process. Returns a list, one per rank."""
    if get_world_size() == 1:
        return [obj]
    out: List[Any] = [None] * get_world_size()
    dist.all_gather_object(out, obj)
    return out


def all_reduce(tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
    """Reduce ``tensor`` in place across processes with ``op`` ("sum" or "mean"); returns it."""
    if op not in ("sum", "mean"):
        raise ValueError(f"all_reduce: op must be 'sum' or 'mean', got {op!r}")
    if get_world_size() == 1:
        return tensor
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    if op == "mean":
        tensor /= get_world_size()
    return tensor


def reduce_dict(input_dict: Dict[str, torch.Tensor], average: bool = True) -> Dict[str, torch.Tensor]:
    """All-reduce a dict of scalar tensors (same keys on every rank); every rank gets the result."""
    if get_world_size() == 1 or not input_dict:
        return dict(input_dict)
    with torch.no_grad():
        names = sorted(input_dict.keys())
        values = torch.stack([input_dict[k].detach().float().reshape(()) for k in names])
        all_reduce(values, op="mean" if average else "sum")
    return {k: v for k, v in zip(names, values)}
