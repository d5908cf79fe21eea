"""Start one process per device (or per CPU worker) and run a function in each.

``launch`` covers three cases: a single process (no torch.distributed), ``--num-gpus N``
(spawns N local workers: nccl with GPUs, gloo on CPU-only machines), and a process
started by torchrun (reads RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR from the env).
"""
import logging
import os
import math
import re
import socket
from datetime import timedelta
from urllib.parse import urlparse
from typing import Any, Callable, Optional, Sequence

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from ..utils import comm
from ..utils.errors import UserInputError

__all__ = ["launch", "find_free_port", "started_by_torchrun", "DEFAULT_RENDEZVOUS_TIMEOUT"]

logger = logging.getLogger(__name__)

DEFAULT_TIMEOUT = timedelta(minutes=30)
# How long the workers wait for each other at --dist-url before giving up (torch's own
# default is the 30-minute collective timeout, so a wrong address used to hang that long).
DEFAULT_RENDEZVOUS_TIMEOUT = timedelta(seconds=60)


def find_free_port() -> int:
    """A TCP port that is free on this machine now."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    return port


def started_by_torchrun() -> bool:
    """Whether this process was started by torchrun (or another env:// launcher)."""
    return all(k in os.environ for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"))


def _backend() -> str:
    return "nccl" if torch.cuda.is_available() else "gloo"


def launch(
    main_func: Callable[..., Any],
    num_gpus_per_machine: int,
    *,
    num_machines: int = 1,
    machine_rank: int = 0,
    dist_url: Optional[str] = None,
    args: Sequence[Any] = (),
    timeout: timedelta = DEFAULT_TIMEOUT,
    rendezvous_timeout: timedelta = DEFAULT_RENDEZVOUS_TIMEOUT,
) -> None:
    """Run ``main_func(*args)`` in every worker.

    Args:
        main_func: the function each worker runs (must be picklable: a module-level function).
        num_gpus_per_machine: workers on this machine; on a machine without GPUs these are
            CPU workers on the gloo backend.
        num_machines: machines in the job.
        machine_rank: this machine's index.
        dist_url: init method, e.g. "tcp://host:port"; None or "auto" picks a free local
            port (single machine only).
        args: arguments of ``main_func``.
        timeout: timeout of collective operations.
        rendezvous_timeout: how long the workers wait for each other at ``dist_url`` (an
            address that cannot be reached, a machine that was never started) before each
            stops with a one-line error (``train_net.py --dist-timeout``).
    """
    if started_by_torchrun():
        world_size = int(os.environ["WORLD_SIZE"])
        if world_size > 1 and not dist.is_initialized():
            local_rank = int(os.environ["LOCAL_RANK"])
            if torch.cuda.is_available():
                torch.cuda.set_device(local_rank)
            dist.init_process_group(backend=_backend(), init_method="env://", timeout=timeout)
            comm.set_local_rank(local_rank)
            comm.synchronize()
        main_func(*args)
        return

    if num_gpus_per_machine < 1 or num_machines < 1:
        raise UserInputError(
            f"launch: --num-gpus ({num_gpus_per_machine}) and --num-machines ({num_machines}) must be >= 1"
        )
    if dist_url not in (None, "auto"):
        _check_dist_url(str(dist_url))
    seconds = rendezvous_timeout.total_seconds() if isinstance(rendezvous_timeout, timedelta) else float("nan")
    if not (math.isfinite(seconds) and seconds > 0):
        raise UserInputError(f"launch: --dist-timeout {rendezvous_timeout} must be a positive number of seconds")
    if not 0 <= machine_rank < num_machines:
        raise UserInputError(f"launch: --machine-rank {machine_rank} is not in [0, {num_machines})")
    world_size = num_machines * num_gpus_per_machine
    if world_size == 1:
        main_func(*args)
        return
    if torch.cuda.is_available() and num_gpus_per_machine > torch.cuda.device_count():
        raise UserInputError(
            f"launch: --num-gpus {num_gpus_per_machine} but only {torch.cuda.device_count()} GPUs are visible"
        )
    if dist_url in (None, "auto"):
        if num_machines > 1:
            raise UserInputError("launch: --dist-url must be given (tcp://host:port) with several machines")
        dist_url = f"tcp://127.0.0.1:{find_free_port()}"
    mp.start_processes(
        _distributed_worker,
        nprocs=num_gpus_per_machine,
        args=(main_func, world_size, num_gpus_per_machine, machine_rank, dist_url, tuple(args), timeout,
              rendezvous_timeout),
        daemon=False,
        start_method="spawn",
    )


def _check_dist_url(dist_url: str) -> None:
    """Refuse a --dist-url that cannot work: not a URL, or a tcp:// one without a usable port
    (port 0 would make the first worker listen on a random port the others never learn)."""
    if not re.match(r"^[a-z]+://", dist_url):
        raise UserInputError(
            f"launch: --dist-url {dist_url!r} is not a URL: give tcp://host:port (or file:///path, env://), or auto"
        )
    url = urlparse(dist_url)
    if url.scheme != "tcp":
        return
    try:
        port = url.port
    except ValueError:
        port = -1
    if not url.hostname or port is None or not 1 <= port <= 65535:
        what = "has no host" if not url.hostname else "has no port" if port is None else (
            "has port 0, which the other workers cannot find" if port == 0 else "has no valid port")
        raise UserInputError(
            f"launch: --dist-url {dist_url!r} {what}: give tcp://host:port with a free port in 1-65535 "
            "(every machine the same), or --dist-url auto on one machine"
        )


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0].rstrip(".") if lines else type(e).__name__


def _rendezvous(dist_url: str, rank: int, world_size: int, timeout: timedelta):
    """The store all workers meet at, within ``timeout``; raises UserInputError otherwise."""
    try:
        store, _, _ = next(dist.rendezvous(dist_url, rank, world_size, timeout=timeout))
    except Exception as e:  # DistStoreError (timed out), RuntimeError (bad address), ValueError
        raise UserInputError(
            f"launch: the {world_size} workers did not meet at --dist-url {dist_url} within "
            f"{timeout.total_seconds():g} s (--dist-timeout): {_first_line(e)}; check the address and port (this "
            "machine's or one every machine reaches) and that every machine of the job was started"
        ) from None
    return store


def _distributed_worker(
    local_rank: int,
    main_func: Callable[..., Any],
    world_size: int,
    num_gpus_per_machine: int,
    machine_rank: int,
    dist_url: str,
    args: Sequence[Any],
    timeout: timedelta,
    rendezvous_timeout: timedelta = DEFAULT_RENDEZVOUS_TIMEOUT,
) -> None:
    global_rank = machine_rank * num_gpus_per_machine + local_rank
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
    elif "OMP_NUM_THREADS" not in os.environ:
        # CPU workers share the cores instead of each starting one thread per core
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // num_gpus_per_machine))
    # the rendezvous (and the backend's connection of the workers) waits rendezvous_timeout;
    # the collectives of training wait `timeout`
    store = _rendezvous(dist_url, global_rank, world_size, rendezvous_timeout)
    try:
        dist.init_process_group(backend=_backend(), store=store, world_size=world_size, rank=global_rank,
                                timeout=timeout)
    except Exception as e:
        raise UserInputError(
            f"launch: process group initialisation failed at --dist-url {dist_url} ({_first_line(e)}); check the "
            "address"
        ) from None
    store.set_timeout(timeout)
    comm.set_local_rank(local_rank)
    comm.synchronize()
    try:
        main_func(*args)
        # every worker leaves the group together: destroying it while another worker is still
        # in its last collective can abort the process ("terminate called without an active
        # exception", seen on CPU with gloo)
        comm.synchronize()
    finally:
        dist.destroy_process_group()
