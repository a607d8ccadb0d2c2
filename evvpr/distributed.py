"""Devices, and the process group of a run launched by ``torchrun``: joining and leaving it, gathering Python
objects, barriers, BatchNorm buffers."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from evvpr.errors import DeviceError


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def torch_device(name: str, index: int | None = None) -> torch.device:
    """``cpu`` or ``cuda`` (GPU ``index``, under torchrun the local rank); a DeviceError when torch sees no GPU."""
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError(name, "torch sees no CUDA device")
    return torch.device(name if name == "cpu" or index is None else f"{name}:{index}")


def init_world(device_name: str) -> World:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1): gloo on CPU, nccl on CUDA."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return World()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_name == "cuda" else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def close_world(world: World) -> None:
    if world.distributed and dist.is_initialized():
        dist.destroy_process_group()


def gather_objects(world: World, obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order (one process: ``[obj]``)."""
    if not world.distributed:
        return [obj]
    out: list[Any] = [None] * world.size
    dist.all_gather_object(out, obj)
    return out


def any_rank(world: World, flag: bool, device: torch.device) -> bool:
    """True on every rank when ``flag`` is true on any (one process: ``flag``)."""
    if not world.distributed:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def barrier(world: World) -> None:
    if world.distributed:
        dist.barrier()


def sync_buffers(model: nn.Module, world: World) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank. DDP broadcasts them before each
    training forward, but each rank's own forward then updates them with its own batch, so after training
    steps the ranks' eval-mode networks differ unless synchronised."""
    if world.distributed:
        for buffer in model.buffers():
            dist.broadcast(buffer, src=0)

