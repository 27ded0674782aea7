"""Forecasting splits on Argoverse 2 logs, ``train-forecast --kind av2`` and the real-data report.

The sample's logs are cut to their first annotation frames in a temporary folder
(the other files are linked, not copied) so that each test runs in seconds.
Skipped when VMN_AV2_SAMPLE is unset.
"""
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.cli import main
from eval.config import load_config
from forecasting.datasets.av2 import forecast_splits
from forecasting.map_sources import GroundTruthMap
from forecasting.samples import ForecastDataConfig, extract_samples
from vmn.datasets.av2 import find_logs

SAMPLE = os.environ.get("VMN_AV2_SAMPLE")
pytestmark = pytest.mark.skipif(not SAMPLE, reason="VMN_AV2_SAMPLE is not set")
TRAIN_LOG, TEST_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede", "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
KEEP_FRAMES = {TRAIN_LOG: 90, TEST_LOG: 45}   # 9 s of the train log (train + val), 4.5 s of the test log
FAST = ["--set", "forecast_train.epochs=1", "--set", "forecast_train.num_threads=1"]

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def short_root(tmp_path_factory):
    """The sample's two logs with their annotations cut to the first KEEP_FRAMES timestamps."""
    import pandas as pd

    root = tmp_path_factory.mktemp("av2-short")
    for log in find_logs(SAMPLE):
        folder = root / log.parent.name / log.name
        folder.mkdir(parents=True)
        for item in log.iterdir():
            if item.name != "annotations.feather":
                (folder / item.name).symlink_to(item)
        table = pd.read_feather(log / "annotations.feather")
        kept = np.unique(table["timestamp_ns"])[: KEEP_FRAMES[log.name]]
        table[table["timestamp_ns"].isin(kept)].reset_index(drop=True).to_feather(folder / "annotations.feather")
    return root


@pytest.mark.slow
def test_forecast_splits_hold_the_test_log_out(short_root):
    config = ForecastDataConfig()
    splits = forecast_splits(short_root, horizon_s=config.future_steps * config.dt)
    logs = {name: {f.frame_id.split("/")[0] for f in frames} for name, frames in splits.items()}
    assert logs == {"train": {TRAIN_LOG}, "val": {TRAIN_LOG}, "test": {TEST_LOG}}
    assert len(splits["test"]) == KEEP_FRAMES[TEST_LOG]
    # No val target is a train target: the train futures end before the first val frame.
    last_train, first_val = splits["train"][-1].timestamp, splits["val"][0].timestamp
    assert last_train + config.future_steps * config.dt < first_val
    for name, frames in splits.items():
        samples = extract_samples(frames, GroundTruthMap(), config)
        assert samples, name
        for s in samples[::50]:
            assert s.history.shape == (config.history_steps, 3) and s.future.shape == (config.future_steps, 2)
            assert s.neighbors.shape[1:] == (config.history_steps, 3) and s.map.elements
            assert np.isfinite(s.future).all() and s.history_valid[-1]


def test_forecast_splits_refuse_bad_roots(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        forecast_splits(tmp_path / "missing")
    with pytest.raises(ValueError, match="at least two Argoverse 2 sensor logs.*found 0"):
        forecast_splits(tmp_path)
    (one,) = [log for log in find_logs(SAMPLE) if log.name == TEST_LOG]
    with pytest.raises(ValueError, match="found 1"):
        forecast_splits(one)


@pytest.mark.slow
def test_train_forecast_kind_av2_end_to_end(short_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-forecast", "--kind", "av2", "--data", str(short_root), "--map-source", "gt",
                 "--out", str(out), "--no-progress", *FAST]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["forecasting"]) == {"gt", "cv", "ctrv"}
    assert all(math.isfinite(m["minFDE"]) and m["samples"] > 0 for m in metrics["forecasting"].values())
    assert "samples:" in capsys.readouterr().out


def bad_root_command(command: str, root: Path, out: Path) -> list[str]:
    if command == "train-forecast":
        return ["train-forecast", "--kind", "av2", "--map-source", "none", "--data", str(root), "--out", str(out)]
    return ["report", "--real-data", str(root), "--out", str(out)]


@pytest.mark.parametrize("command", ["train-forecast", "report"])
def test_bad_roots_give_a_one_line_error(command, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for root, message in ((tmp_path / "missing", "no such folder"), (tmp_path / "empty", "sensor logs")):
        assert main(bad_root_command(command, root, tmp_path / "out")) == 2
        error = capsys.readouterr().err.strip()
        assert message in error and "\n" not in error, error


def test_report_options_are_checked(tmp_path, capsys):
    assert main(["report", "--real-data", str(tmp_path)]) == 2
    assert "needs --out" in capsys.readouterr().err
    assert main(["report", "--run", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "go with --real-data" in capsys.readouterr().err


@pytest.fixture
def tiny_fusion_checkpoint(tmp_path):
    """An untrained tiny fusion VectorMapNet, saved as a map.pt."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "vmn"))
    from test_model_helpers import tiny_model_config
    from vmn.model.checkpoint import save_checkpoint
    from vmn.model.vectormapnet import build_model

    config = tiny_model_config("fusion")
    torch.manual_seed(0)
    path = tmp_path / "map.pt"
    save_checkpoint(path, {"config": {"map_model": dataclasses.asdict(config)},
                           "model": build_model(config).state_dict()})
    return path


@pytest.mark.slow
def test_real_data_report_writes_figures_markdown_and_finite_numbers(short_root, tmp_path,
                                                                     tiny_fusion_checkpoint, capsys):
    from eval.realdata import real_data_report
    from forecasting.datasets.av2 import find_scenarios

    # The short logs plus the sample's motion-forecasting scenario, all linked into one root.
    root = tmp_path / "root"
    root.mkdir()
    for item in short_root.iterdir():
        (root / item.name).symlink_to(item)
    (scenario,) = find_scenarios(SAMPLE)
    (root / "scenarios").mkdir()
    (root / "scenarios" / scenario.name).symlink_to(scenario)
    config = load_config(None, ["forecast_train.num_threads=1"])
    out = tmp_path / "real"
    metrics = real_data_report(root, out, config, map_checkpoint=tiny_fusion_checkpoint, epochs=1, progress=True)
    # Each stage says what runs: the training prints unlabeled "epoch N" lines.
    printed = capsys.readouterr().out
    headers = ["reading 2 sensor logs", "forecaster 1 of 2: trajectories only", "forecaster 2 of 2: with the logs'",
               "VectorMapNet"]
    assert all(h in printed for h in headers)
    assert sorted(headers, key=printed.index) == headers
    figures = sorted((out / "figures" / "real").glob("*.png"))
    assert len(figures) == 3 + 1    # the sample's three sweeps, and predicted vs ground truth
    assert all(p.stat().st_size > 10_000 for p in figures)
    for name in ("cv", "none", "gt"):
        m = metrics["forecasting"][name]
        assert all(math.isfinite(m[c]) for c in ("minADE", "minFDE", "MR")) and m["samples"] > 0
    assert metrics["data"]["split"]["test"] == [TEST_LOG]
    assert metrics["data"]["scenarios"] == [scenario.name]
    held_out = metrics["forecasting"]["scenarios"]
    assert {held_out[name]["samples"] for name in ("cv", "none", "gt")} == {held_out["gt"]["samples"]} != {0}
    assert all(math.isfinite(held_out[name]["minFDE"]) for name in ("cv", "none", "gt"))
    assert metrics["map"]["modality"] == "fusion" and 0.0 <= metrics["map"]["chamfer"]["mAP"] <= 1.0
    text = (out / "real_data.md").read_text()
    assert "## Real data: Argoverse 2" in text and "Domain gap" in text and "zero camera BEV features" in text
    assert "on motion-forecasting scenarios" in text and scenario.name in text
    for figure in metrics["figures"]:
        assert f"({figure})" in text and (out / figure).is_file()
    assert json.loads((out / "real_data.json").read_text())["forecasting"]["gt"]["samples"] == m["samples"]
    from eval.report import render_report
    report = render_report({"real_data": metrics}, out)
    assert "## Real data: Argoverse 2" in report and "Domain gap" in report
