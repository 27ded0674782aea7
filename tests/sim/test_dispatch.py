"""The same scenes under every SIMD dispatch (sim/dispatch.py): `vmnbench` restarts itself under
fixed numpy, OpenBLAS and libm kernels, so a parent environment that picks other kernels -- as
another kind of CPU would -- changes no byte of a shard; `generate_dataset` called from another
process makes the same bytes."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import eval.cli
from sim import dispatch
from sim.dataset import generate_dataset, quick_config

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "configs" / "quick.toml"

pinned_here = pytest.mark.skipif(not dispatch.applies(),
                                 reason="the dispatch is pinned on x86-64 only, and not with VMNBENCH_NATIVE_DISPATCH")

#: What another x86-64 CPU selects, made on this one: numpy without AVX-512, OpenBLAS's SSE
#: kernels, glibc's libm without its FMA variants. Each only takes kernels away: safe on any CPU.
OTHER_CPU = {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR", "OPENBLAS_CORETYPE": "Nehalem",
             "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}

#: Imported first by every Python process of a run (PYTHONPATH): it notes each start, and at exit
#: the marker and the numpy dispatch targets of the process that did the work.
PROBE = """\
import atexit, json, os, sys
def _note(**record):
    with open(os.environ["DISPATCH_PROBE_LOG"], "a") as log:
        log.write(json.dumps(record) + "\\n")
_note(started=os.getpid())
def _at_exit():
    numpy = sys.modules.get("numpy")
    if numpy is not None:
        from sim.dispatch import active_numpy_targets
        _note(exited=os.getpid(), mark=os.environ.get("VMNBENCH_DISPATCH"), targets=active_numpy_targets())
atexit.register(_at_exit)
"""


def _generate(tmp_path: Path, name: str, **env) -> tuple[dict[str, bytes], list[dict]]:
    """`vmnbench generate` (as ``python -m eval.cli``) of the quick test split (one scene) in a
    subprocess of this environment with ``env`` on top; its shards' bytes and the probe's log."""
    probe = tmp_path / "probe"
    probe.mkdir(exist_ok=True)
    (probe / "sitecustomize.py").write_text(PROBE)
    log = tmp_path / f"{name}.log"
    inherited = {k: v for k, v in os.environ.items()
                 if k not in (dispatch.MARK, dispatch.NATIVE, "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES")}
    path = os.pathsep.join([str(probe), str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    done = subprocess.run([sys.executable, "-m", "eval.cli", "generate", "--config", str(QUICK), "--splits", "test",
                           "--out", str(tmp_path / name)], capture_output=True, text=True, timeout=300,
                          env={**inherited, "PYTHONPATH": path, "DISPATCH_PROBE_LOG": str(log), **env})
    assert done.returncode == 0, done.stderr
    shards = {p.name: p.read_bytes() for p in sorted((tmp_path / name / "test").glob("*.npz"))}
    assert shards
    return shards, [json.loads(line) for line in log.read_text().splitlines()]


@pytest.mark.slow
@pinned_here
def test_generate_makes_the_same_bytes_whatever_kernels_its_environment_picks(tmp_path):
    plain, plain_log = _generate(tmp_path, "plain")
    other, other_log = _generate(tmp_path, "other", **OTHER_CPU)
    for log in (plain_log, other_log):
        # Started twice (the restart under the fixed environment, once), and the process that
        # generated ran numpy's baseline code only.
        assert sum("started" in r for r in log) == 2, log
        assert [(r["mark"], r["targets"]) for r in log if "exited" in r] == [("fixed", [])], log
    assert other == plain
    # The library from this (unpinned) process: workers spawned under the fixed environment.
    manifest = generate_dataset(quick_config(), tmp_path / "library", seed=0, splits=("test",))
    assert {p.name: p.read_bytes() for p in (tmp_path / "library" / "test").glob("*.npz")} == plain
    assert manifest["splits"]["test"][0]["sha256"]


@pytest.mark.slow
@pinned_here
def test_the_settings_it_overrides_change_the_scenes_when_not_pinned(tmp_path):
    """The check above is not vacuous: with the CPU's own dispatch (VMNBENCH_NATIVE_DISPATCH=1)
    the same two environments give other bytes, where the CPU has the kernels they take away."""
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if not {"avx2", "fma"} <= set(flags.split()):
        pytest.skip("a CPU without AVX2 and FMA runs the fixed kernels anyway")
    plain, log = _generate(tmp_path, "plain", VMNBENCH_NATIVE_DISPATCH="1")
    other, _ = _generate(tmp_path, "other", VMNBENCH_NATIVE_DISPATCH="1", **OTHER_CPU)
    assert sum("started" in r for r in log) == 1   # no restart
    assert other != plain


def test_the_fixed_environment_keeps_other_settings_and_drops_a_conflicting_one():
    env = dispatch.fixed_environment({"GLIBC_TUNABLES": "glibc.malloc.check=3", "NPY_ENABLE_CPU_FEATURES": "X86_V3",
                                      "OPENBLAS_CORETYPE": "SkylakeX", "HOME": "/h"})
    assert env["HOME"] == "/h" and "NPY_ENABLE_CPU_FEATURES" not in env
    assert env["GLIBC_TUNABLES"] == f"glibc.malloc.check=3:{dispatch.GLIBC_HWCAPS}"
    assert env["OPENBLAS_CORETYPE"] == "Nehalem" and env["OPENBLAS_NUM_THREADS"] == "1"
    assert env["NPY_DISABLE_CPU_FEATURES"] == "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
    assert dispatch.fixed_environment(env) == env   # idempotent: the tunable is added once


@pinned_here
def test_the_restart_happens_once_and_only_for_the_program(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(os, "execve", lambda path, argv, env: calls.append((path, argv, env)))
    for key in (*OTHER_CPU, "OPENBLAS_NUM_THREADS", dispatch.MARK):
        monkeypatch.delenv(key, raising=False)
    dispatch.reexec_pinned()
    (path, argv, env), = calls
    assert path == sys.executable and argv == [sys.executable, *sys.orig_argv[1:]]
    assert env[dispatch.MARK] == "fixed" and env["OPENBLAS_CORETYPE"] == "Nehalem"
    monkeypatch.setenv(dispatch.MARK, "fixed")   # a restarted process whose environment was changed since
    dispatch.reexec_pinned()
    assert len(calls) == 1
    monkeypatch.delenv(dispatch.MARK)
    assert eval.cli.main(["run", "--out", str(tmp_path)]) == 2   # main(argv) from Python: no restart
    assert len(calls) == 1
