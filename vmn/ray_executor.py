"""The Ray executor of ``vmn/parallel.py``: one Ray task per item (``benchmark.executor = "ray"``).

Ray is an optional extra (``pip install "vmnbench[ray]"``), imported only here and only when the
executor is chosen. The cluster is the one at the given address, else at ``RAY_ADDRESS``, else a
local one started for the run. Every node must have vmnbench installed and see the dataset folder
at the same path: generation tasks write their shards there, map-prediction tasks read frames.

- **The same results as the local pool.** The items are the caller's fixed list and each task
  computes ``function(state, item)``, which depends on the item and the state alone; the results
  come back in the items' order (a stage's progress moves as they arrive). ``function`` and
  ``state`` are pickled once per call and each worker unpickles them once, into a copy of its
  own as a forked worker has (writable arrays, per-process caches), with one torch thread.
- **The same numbers on another machine.** ``env`` is given to every task's process when it
  starts (Ray's ``runtime_env`` ``env_vars``, unless a cluster started here has it from this
  process already), before it loads numpy: the fixed SIMD dispatch of ``sim/dispatch.py``, so a
  scene is the same bytes on every node.
- **Dying workers.** A task whose process dies (killed, out of memory, its node lost) is run again
  on another, up to ``MAX_RETRIES`` times (Ray's ``max_retries``); the work is only outputs that
  are written atomically (``vmn.io.atomic_output``) or returned, so a killed try leaves no half a
  file. An exception raised by ``function`` is not retried: it is raised here, as the local pool
  raises it.
"""
from __future__ import annotations

import logging
import os
import pickle
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any

MAX_RETRIES = 3
INSTALL = 'pip install "vmnbench[ray]"'
_DRIVER: dict = {}   # this process's connection: the remote function, and whether it called ray.init
_TASK: dict = {}     # a worker's unpickled function and state, by the reference they came under


def require_ray():
    """The ``ray`` module, or one ValueError saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ValueError(f"the Ray executor needs Ray, which is not installed here ({err}): {INSTALL}") from None
    return ray


def ray_imap(function: Callable[[Any, Any], Any], state: Any, items: list, address: str | None = None,
             env: Mapping[str, str] | None = None) -> Iterator:
    """Yield ``function(state, item)`` for each item, in order, each computed in a Ray task."""
    ray = _connect(address)
    from ray import cloudpickle

    options: dict = {"max_retries": MAX_RETRIES}
    # Variables a cluster started here has from this process anyway need no runtime_env, whose
    # workers Ray would start afresh (seconds each) instead of using the ones it started with.
    env = {key: value for key, value in (env or {}).items() if _DRIVER["inherited"].get(key) != value}
    if env:
        options["runtime_env"] = {"env_vars": env}
    shared = [ray.put(cloudpickle.dumps((function, state)))]   # in a list: tasks get the reference, not the bytes
    refs = [_DRIVER["task"].options(**options).remote(shared, item) for item in items]
    done = 0
    try:
        for ref in refs:
            yield pickle.loads(_result(ray, ref))
            done += 1
    finally:
        for ref in refs[done:]:   # stopped early, or failed: the rest is not wanted
            ray.cancel(ref)


def disconnect() -> None:
    """End the connection that ``ray_imap`` opened (and the local cluster it started), if any."""
    if _DRIVER.pop("initialized", False):
        import ray

        ray.shutdown()
    _DRIVER.clear()


def _connect(address: str | None):
    ray = require_ray()
    if not ray.is_initialized():
        # address None: ray.init reads RAY_ADDRESS, else starts a cluster on this machine, whose
        # processes inherit this one's environment
        started_here = address is None and not os.environ.get("RAY_ADDRESS")
        ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
        _DRIVER.update(initialized=True, inherited=dict(os.environ) if started_here else {})
    _DRIVER.setdefault("inherited", {})   # a cluster joined by someone else: nothing is known of it
    if "task" not in _DRIVER:
        _DRIVER["task"] = ray.remote(_run)
    return ray


def _result(ray, ref) -> bytes:
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:   # function raised: that exception, not retried
        cause = getattr(err, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from err
        raise
    except ray.exceptions.RayError as err:
        raise RuntimeError(f"a Ray task's process died {MAX_RETRIES + 1} times before finishing its work "
                           f"(killed, out of memory, or its node lost?): {type(err).__name__}") from err


def _run(shared: list, item) -> bytes:
    """A task: ``function(state, item)``, pickled (the caller gets a copy it owns, arrays writable)."""
    import ray
    from ray import cloudpickle

    (reference,) = shared
    if _TASK.get("key") != reference.hex():
        _TASK.clear()   # an earlier call's function and state: done with
        function, state = cloudpickle.loads(ray.get(reference))
        _TASK.update(key=reference.hex(), function=function, state=state)
        if "torch" in sys.modules:   # as the local pool's workers: one thread (Ray sets OMP_NUM_THREADS=1)
            sys.modules["torch"].set_num_threads(1)
    return cloudpickle.dumps(_TASK["function"](_TASK["state"], item))
