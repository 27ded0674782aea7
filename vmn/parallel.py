"""Fan independent pieces of work out over the cores of one machine.

``--shard i/N`` (``vmn/shards.py``) splits a stage across commands; this splits one command's
work across processes. The workers are forked, so they inherit whatever the work needs (models,
frames, environments) instead of unpickling it; only the items and the results cross between
processes. Each worker runs one torch thread: the suite's models are small enough on a CPU that
a second process gains far more than a second thread.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

_WORKER: dict = {}   # a worker process's function and state


def forked_imap(function: Callable[[Any, Any], Any], state: Any, items: Iterable, workers: int) -> Iterator:
    """Yield ``function(state, item)`` for each item, in order.

    With ``workers`` > 1 and more than one item the calls run in that many forked processes;
    each has its own copy of ``state``, so ``function`` may keep per-process caches in it. A
    worker that dies (killed, out of memory) stops the work with a RuntimeError. Otherwise the
    calls run here, in turn, on ``state`` itself and on this process's torch threads."""
    items = list(items)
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
