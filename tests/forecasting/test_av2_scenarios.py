"""Argoverse 2 motion-forecasting scenarios: finding them, their splits, their samples, the CLI.

Layouts with train / val / test folders are built in tmp_path from symlinks to the
sample's one scenario (never copies). Tests marked ``needs_sample`` skip when
VMN_AV2_SAMPLE is unset; the others check bad input without it.
"""
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import shapely

from eval.cli import main
from forecasting.datasets.av2 import find_scenarios, scenario_splits, scenario_tracks
from forecasting.map_sources import GroundTruthMap
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.transforms import apply
from vmn.datasets.av2 import find_logs
from vmn.datasets.av2_map import find_map_archive, load_city_map

SAMPLE = os.environ.get("VMN_AV2_SAMPLE")
needs_sample = pytest.mark.skipif(not SAMPLE, reason="VMN_AV2_SAMPLE is not set")
SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
FOCAL = "138951"
QUICK = ["--no-progress", "--set", "forecast_train.epochs=1", "--set", "forecast_train.num_threads=1",
         "--set", "forecast_model.d_model=32", "--set", "forecast_model.feedforward=64",
         "--set", "forecast_model.motion_layers=1", "--set", "forecast_model.map_layers=1",
         "--set", "forecast_model.num_regions=3", "--set", "forecast_model.proposals_per_region=2",
         "--set", "forecast_model.num_modes=3"]


def sample_scenario() -> Path:
    return Path(SAMPLE) / "forecasting_scenarios" / SCENARIO_ID


def link_scenario(root: Path, *where: str) -> Path:
    """Link the sample scenario's folder at ``root/<where...>`` (the last part names it)."""
    link = root.joinpath(*where)
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(sample_scenario(), target_is_directory=True)
    return link


@pytest.fixture
def layout(tmp_path):
    """train/<id>, val/<id>-val: the official layout, with the one scenario in both splits under two ids."""
    root = tmp_path / "scenarios"
    link_scenario(root, "train", SCENARIO_ID)
    link_scenario(root, "val", f"{SCENARIO_ID}-val")
    return root


def scenario_ids(frames) -> list[str]:
    return [f.frame_id.split("/")[0] for f in frames]


@needs_sample
def test_find_scenarios_on_the_sample():
    # The sample root also holds two sensor logs: only the scenario folder is found.
    assert [p.name for p in find_scenarios(SAMPLE)] == [SCENARIO_ID]
    assert find_scenarios(sample_scenario()) == [sample_scenario()]


@needs_sample
def test_a_loose_scenario_is_test_only():
    splits = scenario_splits(Path(SAMPLE) / "forecasting_scenarios")
    assert {name: len(frames) for name, frames in splits.items()} == {"train": 0, "val": 0, "test": 1}
    (frame,) = splits["test"]
    assert frame.frame_id == f"{SCENARIO_ID}/000049" and frame.gt_map.of_class("centerline")


@needs_sample
def test_the_nearest_split_folder_names_the_split(layout):
    link_scenario(layout, "val", "test", "late", f"{SCENARIO_ID}-test")   # nearest wins, at any depth
    link_scenario(layout, "extra", f"{SCENARIO_ID}-loose")
    splits = scenario_splits(layout)
    assert {name: scenario_ids(frames) for name, frames in splits.items()} == {
        "train": [SCENARIO_ID], "val": [f"{SCENARIO_ID}-val"],
        "test": [f"{SCENARIO_ID}-loose", f"{SCENARIO_ID}-test"]}
    # Folders above the root do not count: the train folder alone is all test.
    assert scenario_ids(scenario_splits(layout / "train")["test"]) == [SCENARIO_ID]


@needs_sample
def test_a_scenario_in_two_folders_is_refused(tmp_path):
    link_scenario(tmp_path, "train", SCENARIO_ID)
    link_scenario(tmp_path, "val", SCENARIO_ID)
    with pytest.raises(ValueError, match=f"scenario {SCENARIO_ID} appears in more than one folder"):
        find_scenarios(tmp_path)


@needs_sample
def test_samples_of_the_scenario_frame_hold_the_focal_track_on_the_road():
    config = ForecastDataConfig()
    (frame,) = scenario_splits(Path(SAMPLE) / "forecasting_scenarios")["test"]
    tracks, focal = scenario_tracks(sample_scenario())
    focal_track = next(t for t in tracks if t.track_id == focal)
    # The frame is seen from the focal track at step 49, the last observed step.
    np.testing.assert_allclose(frame.ego_pose[:2, 3], [focal_track.x[49], focal_track.y[49]])
    samples = extract_samples([frame], GroundTruthMap(), config)
    assert FOCAL in [s.track_id for s in samples]
    drivable = load_city_map(find_map_archive(sample_scenario())).drivable_area
    for s in samples:
        assert s.history.shape == (config.history_steps, 3) and s.future.shape == (config.future_steps, 2)
        assert s.history_valid[-1] and s.map.elements
        # History steps 39..49, future steps 50..79 of the 110.
        np.testing.assert_allclose(s.future_timestamps, focal_track.timestamps[50:50 + config.future_steps])
        world = apply(s.world_from_agent, s.future)
        if s.agent_type in ("car", "truck", "bus"):
            assert shapely.contains_xy(drivable, world[:, 0], world[:, 1]).mean() >= 0.9, s.track_id
        if s.track_id == FOCAL:
            np.testing.assert_allclose(world, np.c_[focal_track.x, focal_track.y][50:50 + config.future_steps],
                                       atol=1e-6)


@needs_sample
def test_train_forecast_on_scenarios_tests_on_the_loose_one(layout, tmp_path):
    out = tmp_path / "run"
    loose = Path(SAMPLE) / "forecasting_scenarios"
    assert main(["train-forecast", "--dataset", "av2-scenarios", "--root", str(layout), "--map-source", "gt",
                 "--test-data", str(loose), "--out", str(out), *QUICK]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test_data"] == {"root": str(loose), "kind": "av2-scenarios"}
    assert set(metrics["forecasting"]) == {"gt", "cv", "ctrv"}
    assert all(math.isfinite(m["minFDE"]) and m["samples"] >= 1 for m in metrics["forecasting"].values())
    records = [json.loads(line) for line in (out / "forecasts-test.jsonl").read_text().splitlines()]
    assert FOCAL in {r["track_id"] for r in records}


@pytest.mark.slow
@needs_sample
def test_train_on_sensor_logs_and_score_on_a_scenario(tmp_path):
    """``--kind av2`` trains on the sample's sensor logs (cut short here), ``--test-kind`` scores a scenario."""
    import pandas as pd

    root = tmp_path / "logs"
    for log, keep in zip(find_logs(SAMPLE), (90, 5)):    # 9 s of the train log; the test log is not used
        folder = root / log.name
        folder.mkdir(parents=True)
        for item in log.iterdir():
            if item.name != "annotations.feather":
                (folder / item.name).symlink_to(item)
        table = pd.read_feather(log / "annotations.feather")
        kept = np.unique(table["timestamp_ns"])[:keep]
        table[table["timestamp_ns"].isin(kept)].reset_index(drop=True).to_feather(folder / "annotations.feather")
    out = tmp_path / "run"
    assert main(["train-forecast", "--kind", "av2", "--data", str(root), "--map-source", "gt",
                 "--test-data", str(sample_scenario()), "--test-kind", "av2-scenarios", "--out", str(out),
                 *QUICK]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test_data"]["kind"] == "av2-scenarios" and metrics["forecasting"]["gt"]["samples"] >= 1


@needs_sample
def test_training_on_loose_scenarios_explains_the_split_rule(tmp_path, capsys):
    assert main(["train-forecast", "--kind", "av2-scenarios", "--data", str(Path(SAMPLE) / "forecasting_scenarios"),
                 "--map-source", "none", "--out", str(tmp_path / "run")]) == 2
    error = capsys.readouterr().err.strip()
    assert "under a folder named train" in error and "loose scenarios are test only" in error
    assert "\n" not in error


def test_bad_roots_are_refused_without_the_sample(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        find_scenarios(tmp_path / "missing")
    # A link back up the tree does not loop: the walk ends and finds nothing.
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "up").symlink_to(tmp_path, target_is_directory=True)
    with pytest.raises(ValueError, match="no Argoverse 2 forecasting scenarios"):
        find_scenarios(tmp_path)
    with pytest.raises(ValueError, match="6.0 s of future"):
        scenario_splits(tmp_path, horizon_s=8.0)
    cases = [(["--dataset", "av2-scenarios", "--root", str(tmp_path)], "no Argoverse 2 forecasting scenarios"),
             (["--kind", "av2-scenarios", "--data", str(tmp_path / "missing")], "no such folder"),
             (["--kind", "av2-scenarios", "--data", str(tmp_path), "--test-kind", "av2"], "goes with --test-data")]
    for extra, message in cases:
        assert main(["train-forecast", "--map-source", "none", "--out", str(tmp_path / "run"), *extra]) == 2
        error = capsys.readouterr().err.strip()
        assert message in error and "\n" not in error, error
