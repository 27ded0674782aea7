"""Fan independent pieces of work out: over the cores of one machine, or as Ray tasks.

``--shard i/N`` (``vmn/shards.py``) splits a stage across commands; this splits one command's
work across processes. ``imap(function, state, items, workers)`` is the one entry point; where
the calls run is the executor in force (``use_executor``, which ``vmnbench run`` sets from
``benchmark.executor``):

- ``"local"`` (the default): ``workers`` forked processes, which inherit whatever the work
  needs (models, frames, environments) instead of unpickling it; only the items and the results
  cross between processes. Each worker runs one torch thread: the suite's models are small
  enough on a CPU that a second process gains far more than a second thread.
- ``"ray"``: one Ray task per item, on the cluster at ``address`` (``vmn/ray_executor.py``),
  for a call with ``workers`` > 1; how many run at once is the cluster's free CPUs, not
  ``workers``.

``workers`` = 1 keeps the calls in this process on either executor: a caller that never asked to
fan out (a validation pass inside training, a model on a GPU) is not shipped to a cluster.

Either way the items are the same fixed list and each result depends on its item and the state
alone (every item carries its own seed), so both give the same results, in order.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

EXECUTORS = ("local", "ray")
_WORKER: dict = {}   # a worker process's function and state


@dataclass(frozen=True)
class Executor:
    kind: str = "local"                    # one of EXECUTORS
    address: str | None = None             # Ray's cluster; None: RAY_ADDRESS, else one started here
    env: Mapping[str, str] | None = None   # variables every Ray task's process starts with


_CURRENT = [Executor()]


def current_executor() -> Executor:
    return _CURRENT[-1]


@contextmanager
def use_executor(kind: str, address: str | None = None, env: Mapping[str, str] | None = None) -> Iterator[Executor]:
    """Run the ``imap`` calls of the block on ``kind``. For Ray, its absence is a ValueError
    here, before any work; the cluster is joined at the first call that needs it (a run whose
    stages are all done needs none), and a local one started for the block ends with it.
    ``env``: what Ray tasks compute under (``vmnbench run`` gives its fixed SIMD dispatch)."""
    if kind not in EXECUTORS:
        raise ValueError(f"executor: expected one of {', '.join(EXECUTORS)}, got {kind!r}")
    executor = Executor(kind, address or None, dict(env) if env else None)
    if kind == "ray":
        from vmn.ray_executor import require_ray

        require_ray()
    _CURRENT.append(executor)
    try:
        yield executor
    finally:
        _CURRENT.pop()
        if kind == "ray" and all(e.kind != "ray" for e in _CURRENT):
            from vmn.ray_executor import disconnect

            disconnect()


def imap(function: Callable[[Any, Any], Any], state: Any, items: Iterable, workers: int,
         env: Mapping[str, str] | None = None) -> Iterator:
    """Yield ``function(state, item)`` for each item, in order, on the executor in force.

    ``function`` and ``state`` must pickle for Ray (not for the local pool). ``env``: variables
    a Ray task's process must start with (``sim/dispatch.py``'s for scene generation); the local
    pool's processes have this one's environment."""
    executor = current_executor()
    items = list(items)
    if executor.kind == "ray" and workers > 1 and len(items) > 1:
        from vmn.ray_executor import ray_imap

        return ray_imap(function, state, items, executor.address, {**(executor.env or {}), **(env or {})})
    return _local_imap(function, state, items, workers)


#: The name its first callers know (the closed loop, map prediction, the sweep): ``imap`` itself,
#: so they follow the executor in force too.
forked_imap = imap


def _local_imap(function: Callable[[Any, Any], Any], state: Any, items: list, workers: int) -> Iterator:
    """The local executor. With ``workers`` > 1 and more than one item the calls run in that many
    forked processes; each has its own copy of ``state``, so ``function`` may keep per-process
    caches in it. A worker that dies (killed, out of memory) stops the work with a RuntimeError. Otherwise the
    calls run here, in turn, on ``state`` itself and on this process's torch threads."""
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield function(state, item)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    executor = ProcessPoolExecutor(min(workers, len(items)), mp_context=multiprocessing.get_context("fork"),
                                   initializer=_start_worker, initargs=(function, state))
    try:
        yield from executor.map(_call, items)
    except BrokenProcessPool as err:
        raise RuntimeError("a worker process died before finishing its work (killed, or out of memory?): "
                           "run again with fewer workers") from err
    finally:
        executor.shutdown(wait=True, cancel_futures=True)   # also when the caller stops early


def _start_worker(function, state) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER.update(function=function, state=state)


def _call(item):
    return _WORKER["function"](_WORKER["state"], item)
