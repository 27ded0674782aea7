"""One SIMD dispatch for every x86-64 CPU: the environment that ``vmnbench`` computes in.

**Why.** The traffic simulation is chaotic: a last-bit difference in one sine grows into other
traffic, so the scenes (the test split's fingerprint, the baselines keyed by it) and the
closed loop's traffic followed the kind of CPU. Three libraries choose their kernels by the
CPU they run on, and each of them alone changed the quick preset's shard bytes on an AVX-512
machine (BENCHMARKS.md, "The same scenes on every x86-64 CPU"): numpy's dispatched loops,
OpenBLAS's core type, and glibc's libm (its FMA variants of ``sin``, ``exp``, ``pow``...).
Each library reads its setting from the environment once, when it is loaded, so the settings
must be in place before the process imports numpy:

- ``NPY_DISABLE_CPU_FEATURES``: numpy's dispatch targets above its X86_V2 baseline (numpy 2.x
  names them X86_V3, X86_V4, AVX512_ICL, AVX512_SPR; the pinned 2.4 has exactly these). numpy
  refuses to disable a baseline feature but ignores a target the CPU lacks, so the one value
  works on every x86-64 machine that can run numpy: all of them then run the baseline code.
  Disabling X86_V3 alone is not enough: X86_V4 stays enabled (it must be named too).
- ``OPENBLAS_CORETYPE=Nehalem`` (SSE kernels, which every X86_V2 CPU runs) and
  ``OPENBLAS_NUM_THREADS=1`` (a split of a reduction between threads changes its order).
- ``GLIBC_TUNABLES`` gets ``glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4`` (and the names glibc used
  before 2.33): libm's plain SSE2 functions instead of the variants chosen for FMA CPUs.
  Other C libraries (musl) ignore it.

**How.** The ``vmnbench`` program (``eval.cli.main``) replaces itself once, before it imports
anything heavy, by the same command under this environment (``reexec_pinned``; a marker
variable stops a second replacement), so every command -- generation, the closed loop's
traffic, evaluation -- computes the same on every x86-64 CPU. That was chosen over running
each command's work in spawned workers because one ``exec`` (about 0.05 s, before numpy is
loaded) covers every command and keeps the process the user started: its pid, its signals,
its exit status, its standard streams.

A library caller's process was started without it, and its numpy is loaded by the time
``sim.dataset.generate_dataset`` runs: that function then generates its scenes in spawned
worker processes started under this environment (``pinned_pool``), so its shards are the
program's, byte for byte. A warning would have been smaller, but it would have left the
in-process benchmark (``eval.benchmark.run_benchmark``, which the quick-gate test calls) on
other scenes than ``vmnbench run``: the scenes are the benchmark's identity, worth starting
the workers (about 2 s, once per process: the pool is kept). The rest of an in-process run
(training, the closed loop) follows the process's own dispatch; run it through ``vmnbench``
for the pinned numbers.

``VMNBENCH_NATIVE_DISPATCH=1`` turns all of this off (the CPU's fastest kernels; the scenes
then follow the CPU again). On other architectures (ARM) nothing is changed: their kernels
differ from x86's anyway (README.md, "Same numbers on another machine").
"""
from __future__ import annotations

import os
import platform
import sys
from contextlib import contextmanager

#: numpy's dispatch targets above the X86_V2 baseline, all disabled (see the module docstring).
NUMPY_DISABLED = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
OPENBLAS_CORE = "Nehalem"
#: glibc >= 2.33 names, then the ``*_Usable`` names of 2.26 to 2.32; each ignores the other's.
GLIBC_HWCAPS = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX2_Usable,-FMA_Usable,-FMA4_Usable"
#: Set in the replaced process (and so in its children): no second replacement.
MARK = "VMNBENCH_DISPATCH"
#: ``1``: leave the CPU's own dispatch alone (no replacement, no pinned workers).
NATIVE = "VMNBENCH_NATIVE_DISPATCH"


def applies() -> bool:
    """Whether the dispatch is pinned here: on x86-64, unless ``VMNBENCH_NATIVE_DISPATCH`` is set."""
    return platform.machine().lower() in ("x86_64", "amd64") and os.environ.get(NATIVE, "") in ("", "0")


def kernels() -> str:
    """The kernels generated scenes are computed with: "fixed" where the dispatch is pinned, else
    "native" (the CPU's own). Datasets record it, since the two give other scenes."""
    return "fixed" if applies() else "native"


def settings(environ=None) -> dict[str, str]:
    """The variables the fixed dispatch sets, with their values for ``environ`` (default
    ``os.environ``: its own ``GLIBC_TUNABLES`` are kept), the marker included."""
    environ = os.environ if environ is None else environ
    tunables = environ.get("GLIBC_TUNABLES", "")
    if GLIBC_HWCAPS not in tunables.split(":"):
        tunables = f"{tunables}:{GLIBC_HWCAPS}" if tunables else GLIBC_HWCAPS
    return {"NPY_DISABLE_CPU_FEATURES": NUMPY_DISABLED, "OPENBLAS_CORETYPE": OPENBLAS_CORE,
            "OPENBLAS_NUM_THREADS": "1", "GLIBC_TUNABLES": tunables, MARK: "fixed"}


def fixed_environment(environ=None) -> dict[str, str]:
    """``environ`` (default ``os.environ``) with the fixed dispatch settings and the marker."""
    environ = os.environ if environ is None else environ
    # numpy refuses NPY_ENABLE_CPU_FEATURES beside NPY_DISABLE_CPU_FEATURES
    return {**{k: v for k, v in environ.items() if k != "NPY_ENABLE_CPU_FEATURES"}, **settings(environ)}


def environment_is_fixed() -> bool:
    """Whether this process's environment holds the fixed settings (the marker aside)."""
    return "NPY_ENABLE_CPU_FEATURES" not in os.environ and all(
        os.environ.get(key) == value for key, value in settings().items() if key != MARK)


def active_numpy_targets() -> list[str]:
    """numpy's dispatch targets this process's numpy uses (it is imported); [] when pinned."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:   # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    return [target for target in umath.__cpu_dispatch__ if umath.__cpu_features__.get(target)]


def process_is_pinned() -> bool:
    """Whether this process computes with the fixed dispatch: its environment holds the settings
    and its numpy, if loaded, was loaded with them (an environment set later comes too late)."""
    return environment_is_fixed() and ("numpy" not in sys.modules or not active_numpy_targets())


def worker_environment() -> dict[str, str] | None:
    """The variables a worker started elsewhere (a Ray task, on any node) must start with to
    compute as this process does: the fixed settings where this process is pinned, else None."""
    return settings() if applies() and process_is_pinned() else None


def reexec_pinned() -> None:
    """Replace this process by the same command under ``fixed_environment()``, unless the
    dispatch is not pinned here, is pinned already, or this process is such a replacement.

    For a program's first statement (``eval.cli.main``): the command is rerun from the start."""
    if not applies() or MARK in os.environ or environment_is_fixed():
        return
    argv = [sys.executable, *sys.orig_argv[1:]]
    env = fixed_environment()
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    if os.name != "posix":   # Windows' exec returns to the shell at once: wait for a child instead
        import subprocess

        sys.exit(subprocess.run(argv, env=env).returncode)
    try:
        os.execve(sys.executable, argv, env)
    except OSError as err:
        print(f"vmnbench: warning: could not restart with the fixed SIMD dispatch ({err}); "
              "numbers may follow this CPU", file=sys.stderr)


def warn_if_unpinned() -> None:
    """Warn when the environment is fixed but this process's numpy still dispatches above its
    baseline (a numpy whose targets have other names than ``NUMPY_DISABLED``'s)."""
    if applies() and environment_is_fixed() and (active := active_numpy_targets()):
        import warnings

        warnings.warn(f"numpy dispatches to {', '.join(active)} despite NPY_DISABLE_CPU_FEATURES="
                      f"{NUMPY_DISABLED!r}: this numpy's scenes follow the CPU (sim/dispatch.py)", stacklevel=2)


_POOL: dict = {}   # this process's pinned pool: pid, processes, pool (and the pid whose atexit ends it)


@contextmanager
def pinned_pool(processes: int):
    """A ``multiprocessing.Pool`` of ``processes`` spawned workers started under the fixed
    environment (this process's ``os.environ`` holds it only while they start).

    The pool is kept for the next call with as many processes (its workers import the
    simulator once, about 2 s; a scene does not depend on what its process made before), and
    ended at exit or when a call fails (an interrupted call leaves no work queued in it)."""
    import multiprocessing

    if _POOL.get("pid") != os.getpid() or _POOL.get("processes") != processes:
        _end_pool()
        fixed = settings()
        saved = {key: os.environ.get(key) for key in (*fixed, "NPY_ENABLE_CPU_FEATURES")}
        try:
            os.environ.pop("NPY_ENABLE_CPU_FEATURES", None)
            os.environ.update(fixed)
            pool = multiprocessing.get_context("spawn").Pool(processes)   # starts every worker now
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
        _POOL.update(pid=os.getpid(), processes=processes, pool=pool)
        if _POOL.get("atexit") != os.getpid():
            import atexit

            atexit.register(_end_pool)   # terminate() marks it ended: no warning when it is collected
            _POOL["atexit"] = os.getpid()
    try:
        yield _POOL["pool"]
    except BaseException:
        _end_pool()
        raise


def _end_pool() -> None:
    if _POOL.get("pid") == os.getpid():
        _POOL.pop("pool").terminate()
        del _POOL["pid"], _POOL["processes"]
