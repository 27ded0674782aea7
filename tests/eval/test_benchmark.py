"""The whole benchmark on configs/quick.toml: files, schema, stage skipping, determinism, --pred-maps."""
import json
from pathlib import Path

import pytest

from eval.benchmark import run_benchmark
from eval.cli import main
from eval.config import load_config
from vmn.io import read_maps, write_maps

QUICK = Path(__file__).resolve().parents[2] / "configs" / "quick.toml"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    config = load_config(QUICK, [f"benchmark.data_root='{root / 'data'}'", f"benchmark.checkpoints='{root}/none'"])
    out = root / "run"
    logs = []
    metrics = run_benchmark(config, out, seed=0, config_path=str(QUICK), log=logs.append)
    return config, root, out, metrics, logs


def test_run_writes_metrics_report_and_figures(quick_run):
    _, _, out, metrics, _ = quick_run
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["schema_version"] == 1
    assert set(on_disk) >= {"map", "forecasting", "gap_closure", "sensitivity", "closed_loop", "paired", "timings"}
    assert set(on_disk["forecasting"]) >= {"cv", "none", "gt", "pred"}
    for setting in on_disk["forecasting"].values():
        assert set(setting) >= {"minADE", "minFDE", "MR", "MR_nuscenes", "brier_minFDE", "ci95", "num_samples"}
    counts = {s["num_samples"] for s in on_disk["forecasting"].values()}
    assert len(counts) == 1 and counts.pop() > 0  # every setting scored on the same samples
    assert set(on_disk["closed_loop"]) >= {"gt", "none"}
    assert 0.0 <= on_disk["map"]["chamfer"]["mAP"] <= 1.0
    report = (out / "report.md").read_text()
    assert "## Motion forecasting" in report and "## Closed loop" in report
    assert {p.name for p in (out / "figures").glob("*.png")} == {
        "bev-pred-vs-gt.png", "forecasts-over-maps.png", "minFDE-vs-map-quality.png"}


def test_a_second_run_skips_unchanged_stages_and_gives_the_same_numbers(quick_run):
    config, _, out, metrics, _ = quick_run
    logs = []
    again = run_benchmark(config, out, seed=0, config_path=str(QUICK), log=logs.append)
    assert any("generate] inputs unchanged" in line for line in logs)
    assert any("train-map] inputs unchanged" in line for line in logs)
    assert again["forecasting"] == metrics["forecasting"]
    assert again["map"] == metrics["map"]


def test_pred_maps_scores_another_mapper(quick_run, tmp_path):
    config, _, out, metrics, _ = quick_run
    # "Another mapper" here: the ground truth itself, written as predictions for every split.
    gt = []
    for split in ("train", "val", "test"):
        from forecasting.frames_io import load_split

        gt += [f.gt_map for f in load_split(Path(metrics["run"]["data"]), split)]
    pred_file = tmp_path / "perfect.jsonl"
    write_maps(pred_file, gt)
    result = run_benchmark(config, tmp_path / "run", seed=0, pred_maps=pred_file, config_path=str(QUICK),
                           log=lambda _: None)
    assert result["map"]["chamfer"]["mAP"] == pytest.approx(1.0)
    assert len(read_maps(pred_file)) == len(gt)


def test_run_command_refuses_a_missing_config(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path)]) == 2
    assert "--config" in capsys.readouterr().err
