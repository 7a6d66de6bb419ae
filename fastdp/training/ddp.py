"""DDP in one place: this process's rank, the process group's life, and the collectives training
uses (each one a no-op when the process trains alone)."""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist

from fastdp.training.rng import capture_rng_state


@dataclass(frozen=True)
class Ranks:
    """This process's place under torchrun (rank 0 of 1 when run alone)."""

    rank: int = 0
    local_rank: int = 0
    world: int = 1

    @classmethod
    def from_env(cls) -> Ranks:
        env = os.environ
        return cls(
            int(env.get("RANK", "0")),
            int(env.get("LOCAL_RANK", "0")),
            int(env.get("WORLD_SIZE", "1")),
        )

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that logs, evaluates and writes files."""
        return self.rank == 0


@contextmanager
def process_group(device: torch.device, world: int) -> Iterator[None]:
    """Join the process group (NCCL on CUDA, gloo on CPU) for the run when torchrun started
    several ranks and none is joined yet; leave it afterwards."""
    init_here = world > 1 and not dist.is_initialized()
    if init_here:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        backend = "nccl" if device.type == "cuda" else "gloo"
        # rank 0 alone evaluates; the others wait at the next collective for as long as that takes
        dist.init_process_group(backend, timeout=datetime.timedelta(hours=2))
    try:
        yield
    finally:
        if init_here:
            dist.destroy_process_group()


def wrap(model: torch.nn.Module, device: torch.device, world: int) -> torch.nn.Module:
    """`model` in DistributedDataParallel under torchrun, as it is alone."""
    if world == 1:
        return model
    device_ids = [device.index] if device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=device_ids)


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()


def mean_over_ranks(value: torch.Tensor, world: int) -> float:
    if world > 1:
        value = value.clone()
        dist.all_reduce(value)
        value /= world
    return float(value)


def from_rank0(value, world: int):
    """Rank 0's `value` (a picklable object) on every rank."""
    if world > 1:
        holder = [value]
        dist.broadcast_object_list(holder, src=0)
        value = holder[0]
    return value


def rank0_decides(flag: bool, world: int) -> bool:
    """Rank 0's `flag` on every rank (so that all stop at the same epoch)."""
    return bool(from_rank0(flag, world))


def gather_rng(world: int, rank: int) -> list[dict]:
    """Every rank's RNG state, gathered on rank 0 (others get [])."""
    state = capture_rng_state()
    if world == 1:
        return [state]
    states = [None] * world if rank == 0 else None
    dist.gather_object(state, states, dst=0)
    return states or []
