"""What both trainers need to run under ``torchrun``: this process's rank and the world size,
and its share of an epoch's batches.

With ``WORLD_SIZE`` > 1 (set by ``torchrun``) the first call joins the process group (gloo,
so CPU machines fan out too); a plain run is rank 0 of a world of 1 and never touches
``torch.distributed``.
"""
from __future__ import annotations

import os
from typing import Sequence, TypeVar

import torch.distributed as dist

T = TypeVar("T")


def rank_and_world() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def deal(batches: Sequence[T], rank: int, world: int) -> list[T]:
    """This rank's batches, dealt round-robin; a last partial round is dropped so that every
    rank takes the same number of steps (DDP's gradient all-reduce needs all of them each step)."""
    usable = len(batches) - len(batches) % world if world > 1 else len(batches)
    return list(batches[rank:usable:world])
