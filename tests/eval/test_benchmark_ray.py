"""The quick benchmark with ``benchmark.executor = "ray"`` on a local cluster of two CPUs writes the
local executor's shards, predicted maps and metrics.json (issue 33)."""
import json
from pathlib import Path

import pytest

from eval.benchmark import run_benchmark
from eval.config import load_config

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "configs" / "quick.toml"


def _run(root: Path, name: str, executor: str) -> tuple[Path, Path, dict]:
    """The quick preset, trained from scratch, on ``executor`` with two workers: its data folder,
    run folder and metrics.json less what differs between any two runs (timings, the data path)."""
    config = load_config(QUICK, [f"benchmark.data_root='{root / name / 'data'}'",
                                 f"benchmark.checkpoints='{root}/none'", "benchmark.workers=2",
                                 f"benchmark.executor='{executor}'"])
    out = root / name / "run"
    run_benchmark(config, out, seed=0, config_path=str(QUICK), log=lambda _: None)
    metrics = json.loads((out / "metrics.json").read_text())
    metrics.pop("timings")
    (data,) = (root / name / "data").iterdir()
    assert metrics["run"].pop("data") == str(data)
    return data, out, metrics


def _files(folder: Path, pattern: str) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.glob(pattern))}


@pytest.mark.slow
def test_the_quick_run_on_ray_writes_the_local_runs_files_and_metrics(tmp_path):
    ray = pytest.importorskip("ray")
    local_data, local_out, local = _run(tmp_path, "local", "local")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        ray_data, ray_out, remote = _run(tmp_path, "ray", "ray")
    finally:
        ray.shutdown()
    shards = _files(local_data, "*/*.npz")
    assert shards and _files(ray_data, "*/*.npz") == shards
    assert (ray_data / "manifest.json").read_bytes() == (local_data / "manifest.json").read_bytes()
    maps = _files(local_out, "maps/*.jsonl")
    assert len(maps) == 3 and _files(ray_out, "maps/*.jsonl") == maps
    assert remote == local
