"""torch.distributed for training: one process per GPU (or CPU process), started by torchrun.

``torchrun --nproc-per-node N --no-python mbrig train ...`` sets RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR and MASTER_PORT; :func:`distributed_context` reads them, joins the process group
(NCCL on CUDA, gloo on CPU) and leaves it on exit. Without those variables it is a one-process run
and nothing is initialised. Rank 0 ("main") logs and writes checkpoints.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist

from mbrig.train.errors import TrainError

__all__ = ["DistInfo", "distributed_context", "pick_device", "all_reduce_mean", "broadcast_flag", "barrier"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    """This process's place: rank (0..world_size-1), local_rank (on its machine), and the device."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """True on rank 0, which logs and checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """True when more than one process takes part."""
        return self.world_size > 1


def pick_device(preference: str, local_rank: int = 0) -> torch.device:
    """"auto": CUDA (this process's local GPU) when present, else CPU; or "cpu", "cuda", "cuda:N"."""
    if preference == "auto":
        preference = "cuda" if torch.cuda.is_available() else "cpu"
    if preference.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainError(f"device {preference!r} asked for but CUDA is not available here; use --device cpu or auto")
        if preference == "cuda":
            n = torch.cuda.device_count()
            return torch.device("cuda", local_rank % n)
        try:
            return torch.device(preference)
        except RuntimeError:
            raise TrainError(f"device {preference!r} is unknown; use auto, cpu, cuda or cuda:N") from None
    if preference != "cpu":
        raise TrainError(f"device {preference!r} is unknown; use auto, cpu, cuda or cuda:N")
    return torch.device("cpu")


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise TrainError(f"environment variable {name}={raw!r} is not an integer (set by torchrun)") from None


@contextlib.contextmanager
def distributed_context(device_preference: str = "auto", timeout_s: float = 600.0) -> Iterator[DistInfo]:
    """Join the process group torchrun describes (if any) and leave it afterwards.

    Yields a :class:`DistInfo`. On CUDA each process uses GPU ``LOCAL_RANK``.
    """
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    device = pick_device(device_preference, local_rank)
    if world <= 1:
        yield DistInfo(0, 1, 0, device)
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"

    started_here = not dist.is_initialized()
    if started_here:
        dist.init_process_group(backend=backend, rank=rank, world_size=world,
                                timeout=datetime.timedelta(seconds=timeout_s),
                                device_id=device if device.type == "cuda" else None)
    log.info("rank %d/%d joined (%s, %s)", rank, world, backend, device)
    try:
        yield DistInfo(rank, world, local_rank, device)
    finally:
        if started_here and dist.is_initialized():
            dist.destroy_process_group()


def all_reduce_mean(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of ``values`` over all processes (the tensor itself when not distributed)."""
    if not info.distributed:
        return values
    out = values.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / info.world_size


def broadcast_flag(flag: bool, info: DistInfo) -> bool:
    """True on every process when it is True on any (e.g. "stop now")."""
    if not info.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def barrier(info: DistInfo) -> None:
    """Wait for every process (no-op when not distributed)."""
    if info.distributed:
        if info.device.type == "cuda":
            dist.barrier(device_ids=[info.device.index])
        else:
            dist.barrier()
