"""``--shard i/N``: split an embarrassingly parallel stage across N independent processes.

Shard ``i`` of ``N`` takes items ``i, i + N, i + 2N, ...`` of the stage's fixed, ordered work
list (scenes to generate, frames to map, episodes to drive), so any scheduler can launch the
N commands on any machines that share the output folder, in any order. Each shard writes only
its own files; whichever command finds every shard's output present merges them (generation
writes the manifest, closed loop the aggregate metrics), and a plain run without ``--shard``
merges, or finishes whatever a failed shard left undone.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

T = TypeVar("T")


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/N"`` -> ``(i, N)`` with ``0 <= i < N``; ``None`` stays ``None`` (no sharding)."""
    if text is None:
        return None
    index, slash, count = text.partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        i, n = -1, 0
    if not slash or n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: expected i/N with 0 <= i < N, e.g. 0/4")
    return i, n


def shard_items(items: Sequence[T], shard: tuple[int, int] | None) -> list[T]:
    """The items shard ``(i, N)`` owns (all of them without a shard)."""
    if shard is None:
        return list(items)
    i, n = shard
    return list(items[i::n])


def shard_suffix(shard: tuple[int, int] | None) -> str:
    """The file-name tag of a shard's own outputs, e.g. ``.shard-0-of-4``."""
    return "" if shard is None else f".shard-{shard[0]}-of-{shard[1]}"


class ShardView(Sequence):
    """The items of a lazy sequence (e.g. a dataset) that a shard owns, still loaded lazily."""

    def __init__(self, items: Sequence, shard: tuple[int, int] | None):
        self.items = items
        self.indices = shard_items(range(len(items)), shard)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self.items[self.indices[j]] for j in range(*k.indices(len(self)))]
        return self.items[self.indices[k]]
