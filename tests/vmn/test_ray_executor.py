"""The Ray executor (``benchmark.executor = "ray"``, vmn/ray_executor.py) on a local cluster of
two CPUs: the local executor's results, in order; the same shard bytes; a worker that dies is
retried; and a missing Ray is one clear error."""
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from vmn.parallel import forked_imap, imap, use_executor


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    # The work functions below are this file's: the workers get them by value (they cannot import it).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    ray.shutdown()


def _draw(state, item):
    """Per-item seeded work that writes into its copy of the state (writable, as a forked worker's)."""
    offsets, _ = state
    offsets[item % len(offsets)] = item
    import torch

    draws = np.random.default_rng(np.random.SeedSequence([7, item])).normal(size=3)
    return item, (draws + offsets[item % len(offsets)]).tolist(), os.getpid(), torch.get_num_threads()


@pytest.mark.slow
def test_a_work_list_gives_the_local_executors_results_in_order(ray_cluster):
    items = list(range(10))
    local = list(forked_imap(_draw, (np.zeros(4), None), items, workers=2))
    state = (np.zeros(4), None)
    with use_executor("ray"):
        remote = list(imap(_draw, state, items, workers=2))
    assert [r[0] for r in remote] == items and [r[1] for r in remote] == [r[1] for r in local]
    assert os.getpid() not in {r[2] for r in remote} and {r[3] for r in remote} == {1}
    assert not state[0].any()   # the tasks wrote into copies of their own
    with use_executor("ray"):   # a call that asks for one process stays in this one
        assert {r[2] for r in imap(_draw, (np.zeros(4), None), items, workers=1)} == {os.getpid()}


def _dies_on_its_first_try(state, item):
    marker = Path(state) / f"tried-{item}"
    if item == 2 and not marker.exists():
        marker.touch()
        os._exit(1)   # as the kernel's out-of-memory killer would end it
    return item * item


@pytest.mark.slow
def test_a_worker_that_dies_is_retried_and_the_result_is_unchanged(ray_cluster, tmp_path):
    with use_executor("ray"):
        assert list(imap(_dies_on_its_first_try, str(tmp_path), range(5), workers=2)) == [0, 1, 4, 9, 16]
    assert (tmp_path / "tried-2").exists()


def _refuses_one(state, item):
    with open(Path(state) / "tries", "a") as tries:
        tries.write(f"{item}\n")
    if item == 1:
        raise ValueError(f"item {item}: refused")
    return item


@pytest.mark.slow
def test_an_exception_of_the_work_is_raised_as_itself_and_not_retried(ray_cluster, tmp_path):
    with use_executor("ray"), pytest.raises(ValueError, match="item 1: refused"):
        list(imap(_refuses_one, str(tmp_path), range(3), workers=2))
    assert (tmp_path / "tries").read_text().split().count("1") == 1


def _tiny_data() -> dict:
    from sim.dataset import quick_config

    quick = quick_config()
    return {**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 1,
                              "warmup_s": 0.5, "duration_s": 4.0}}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.npz"))} | {
        "manifest.json": (root / "manifest.json").read_bytes()}


@pytest.mark.slow
def test_generation_on_ray_writes_the_same_shards_byte_for_byte(ray_cluster, tmp_path):
    """The tasks start under the fixed SIMD dispatch of sim/dispatch.py (runtime_env env_vars), as
    the local pinned pool does: this unpinned test process's own kernels would give other bytes."""
    from sim.dataset import generate_dataset

    generate_dataset(_tiny_data(), tmp_path / "local", seed=3, workers=2)
    with use_executor("ray"):
        manifest = generate_dataset(_tiny_data(), tmp_path / "ray", seed=3, workers=2)
    assert len(manifest["splits"]["train"]) == len(manifest["splits"]["test"]) == 1
    local, remote = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert len(local) == 3 and remote == local


def test_a_missing_ray_is_one_clear_error_before_any_work(monkeypatch, tmp_path, capsys):
    from eval.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)   # `import ray` fails, as where it is not installed
    with pytest.raises(ValueError, match=r'needs Ray, which is not installed here .*pip install "vmnbench\[ray\]"'):
        with use_executor("ray"):
            pass
    assert main(["run", "--config", "quick", "--executor", "ray", "--workers", "2", "--out", str(tmp_path / "run"),
                 "--set", f"benchmark.data_root='{tmp_path / 'data'}'"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and 'pip install "vmnbench[ray]"' in error
    assert not (tmp_path / "data").exists()   # refused before the first stage


@pytest.mark.parametrize("table, message", [
    ({"executor": "dask"}, "benchmark.executor: expected one of 'local', 'ray', got 'dask'"),
    ({"ray_address": "auto", "workers": 2}, "benchmark.ray_address: a Ray cluster's address is for executor"),
    ({"executor": "ray"}, r"benchmark.workers: the Ray executor fans out .* give workers > 1"),
])
def test_a_bad_executor_setting_is_refused_when_the_config_is_read(table, message):
    from eval.benchmark_config import BenchmarkConfig
    from vmn.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=message):
        from_dict(BenchmarkConfig, table, "benchmark")


@pytest.mark.parametrize("flags, expected", [
    (["--executor", "ray"], {"executor": "ray"}),
    (["--ray-address", "ray://head:10001"], {"executor": "ray", "ray_address": "ray://head:10001"}),
    ([], {}),
])
@pytest.mark.slow
def test_run_sets_the_executor_from_its_flags(monkeypatch, tmp_path, flags, expected):
    import eval.benchmark
    from eval.cli import main

    seen = {}

    def run_benchmark(config, out_dir, **_):
        seen.update(config.table("benchmark"))
        raise ValueError("stopped here")

    monkeypatch.setattr(eval.benchmark, "run_benchmark", run_benchmark)
    assert main(["run", "--config", "quick", "--out", str(tmp_path), *flags]) == 2
    assert {key: seen[key] for key in ("executor", "ray_address") if key in seen} == expected
