"""The whole benchmark on configs/quick.toml: files, schema, stage skipping, determinism, --pred-maps."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from eval.benchmark import run_benchmark
from eval.cli import main
from eval.config import load_config
from eval.run_config import RunConfig
from vmn.io import read_maps, write_maps

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "configs" / "quick.toml"
BASELINES = ROOT / "baselines" / "quick"   # by test split fingerprint: one, the same on every x86-64 CPU


def ship_checkpoints(*args):
    """scripts/ship_checkpoints.py with ``args``, in a process of its own."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, str(ROOT / "scripts" / "ship_checkpoints.py"), *map(str, args)],
                          capture_output=True, text=True)


def rerun(config, finished, folder):
    """``config`` run in a copy (``folder``) of the ``finished`` run's folder -> (the metrics, its
    log lines, the stages it trained)."""
    shutil.copytree(finished, folder)
    logs = []
    result = run_benchmark(config, folder, seed=0, config_path=str(QUICK), log=logs.append)
    return result, logs, [line for line in logs if line.startswith("[train-") and "running" in line]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    from eval.map_protocol import with_protocol
    from vmn.types import MAP_CLASSES

    # The class set written out, as a run resolves it: the cards the tests compare hold it too.
    config = with_protocol(load_config(QUICK, [f"benchmark.data_root='{root / 'data'}'",
                                               f"benchmark.checkpoints='{root}/none'"]), MAP_CLASSES)
    out = root / "run"
    logs = []
    metrics = run_benchmark(config, out, seed=0, config_path=str(QUICK), log=logs.append)
    return config, root, out, metrics, logs


@pytest.mark.slow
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
    sweep = on_disk["closed_loop_sensitivity"]
    assert sweep["points"][0] == {"setting": "gt", "strength": 0.0, "mAP": 1.0,
                                  "score": on_disk["closed_loop"]["gt"]["score"]}
    assert [p["mAP"] for p in sweep["points"]] == sorted((p["mAP"] for p in sweep["points"]), reverse=True)
    assert 0.0 <= on_disk["map"]["chamfer"]["mAP"] <= 1.0
    assert on_disk["protocol"] == {"name": "paper", "classes": ["ped_crossing", "divider", "boundary"],
                                   "lane_centres": "derived",
                                   "settings": {"none": [], "gt": ["ped_crossing", "divider", "boundary"],
                                                "pred": ["ped_crossing", "divider", "boundary"],
                                                "perturbed": ["ped_crossing", "divider", "boundary"]}}
    assert set(on_disk["map"]["chamfer"]["per_class"]) == {"ped_crossing", "divider", "boundary"}
    assert [(band["from_m"], band["to_m"]) for band in on_disk["map_by_range"]] == [(0.0, 15.0), (15.0, None)]
    assert set(on_disk["map_by_range"][1]["frechet"]["per_class"]) == {"ped_crossing", "divider", "boundary"}
    report = (out / "report.md").read_text()
    assert "**Chamfer AP by range**" in report and "| >= 15 m |" in report
    assert "## Motion forecasting" in report and "## Closed loop" in report
    assert "Class protocol `paper`: the ground-truth, predicted and perturbed maps all carry" in report
    consistency = on_disk["consistency"]
    assert consistency["num_scenes"] >= 1 and consistency["ground_truth"]["persistence"] > 0.9
    assert "## Temporal consistency of the predicted map" in report
    assert {p.name for p in (out / "figures").glob("*.png")} == {
        "bev-pred-vs-gt.png", "forecasts-over-maps.png", "minFDE-vs-map-quality.png"}


@pytest.mark.slow
def test_a_second_run_skips_unchanged_stages_and_gives_the_same_numbers(quick_run):
    config, _, out, metrics, _ = quick_run
    logs = []
    again = run_benchmark(config, out, seed=0, config_path=str(QUICK), log=logs.append)
    assert any("generate] inputs unchanged" in line for line in logs)
    assert any("train-map] inputs unchanged" in line for line in logs)
    assert again["forecasting"] == metrics["forecasting"]
    assert again["map"] == metrics["map"]


@pytest.fixture(scope="module")
def perfect_maps(quick_run, tmp_path_factory):
    """"Another mapper": the ground truth itself, written as predictions for every split."""
    from forecasting.frames_io import load_split

    _, root, _, metrics, _ = quick_run
    gt = [f.gt_map for split in ("train", "val", "test") for f in load_split(Path(metrics["run"]["data"]), split)]
    path = root / "perfect.jsonl"
    write_maps(path, gt)
    return path, gt


@pytest.mark.slow
def test_pred_maps_scores_another_mapper(quick_run, perfect_maps, tmp_path):
    config = quick_run[0]
    path, gt = perfect_maps
    result = run_benchmark(config, tmp_path / "run", seed=0, pred_maps=path, config_path=str(QUICK),
                           log=lambda _: None)
    assert result["map"]["chamfer"]["mAP"] == pytest.approx(1.0)
    assert len(read_maps(path)) == len(gt)


@pytest.mark.slow
def test_the_quick_run_passes_the_committed_gate(quick_run, capsys):
    """The quick preset trains its models in the run, for a few steps, so its numbers follow
    the scenes the simulator makes. Those are the same on every x86-64 CPU (sim/dispatch.py), so
    one committed baseline judges every machine, and a test split without one is a failure:
    the scenes changed (re-baseline on purpose), or the fixed dispatch did not hold."""
    from sim import dispatch

    _, _, out, metrics, _ = quick_run
    fingerprint = metrics["run"]["test_data"]
    if not (BASELINES / f"{fingerprint}.json").is_file():
        if not dispatch.applies():
            pytest.skip(f"no committed quick baseline for test split {fingerprint}: the scenes follow the CPU "
                        "here (not x86-64, or VMNBENCH_NATIVE_DISPATCH is set)")
        pytest.fail(f"the quick test split is {fingerprint}, for which no baseline is committed in {BASELINES}: "
                    "the scenes changed (if on purpose, write its baseline with `vmnbench regress --baseline "
                    f"{BASELINES} --run RUN --update` and remove the others) or the fixed SIMD dispatch "
                    "(sim/dispatch.py) did not hold", pytrace=False)
    assert main(["regress", "--baseline", str(BASELINES), "--run", str(out)]) == 0, capsys.readouterr().out


@pytest.mark.slow
def test_the_gate_catches_a_degraded_mapper(quick_run, perfect_maps, tmp_path):
    """Baseline: the benchmark with perfect maps. Candidate: the same maps heavily perturbed."""
    from forecasting.perturb import perturb

    config = quick_run[0]
    path, gt = perfect_maps
    good = tmp_path / "good"
    run_benchmark(config, good, seed=0, pred_maps=path, config_path=str(QUICK), log=lambda _: None)
    baseline = tmp_path / "baseline.json"
    assert main(["regress", "--baseline", str(baseline), "--run", str(good), "--update"]) == 0
    rng = np.random.default_rng(0)
    degraded = tmp_path / "degraded.jsonl"
    write_maps(degraded, [perturb(m, "lateral_shift", 1.5, rng) for m in gt])
    bad = tmp_path / "bad"
    run_benchmark(config, bad, seed=0, pred_maps=degraded, config_path=str(QUICK), log=lambda _: None)
    assert main(["regress", "--baseline", str(baseline), "--run", str(good)]) == 0
    assert main(["regress", "--baseline", str(baseline), "--run", str(bad)]) == 1


def test_run_command_refuses_a_missing_config(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path)]) == 2
    assert "--config" in capsys.readouterr().err


@pytest.mark.slow
def test_shipped_checkpoints_are_used_when_their_cards_match(quick_run, tmp_path):
    """scripts/ship_checkpoints.py packs a run's models with cards; a fresh run with them as
    benchmark.checkpoints trains nothing and scores the same; another config trains again."""
    import subprocess
    import sys

    def ship(*args):
        return subprocess.run([sys.executable, str(ROOT / "scripts" / "ship_checkpoints.py"), *map(str, args)],
                              capture_output=True, text=True)

    config, root, out, metrics, _ = quick_run
    tables = config.tables
    shipped = tmp_path / "shipped"
    done = ship("--run", out, "--out", shipped)
    assert done.returncode == 0, done.stderr
    card = json.loads((shipped / "map.json").read_text())
    assert card["data_manifest"] == metrics["run"]["data_manifest"] and card["training"]
    assert card["test_metrics"]["chamfer"] == metrics["map"]["chamfer"]["mAP"]
    assert card["test_inference"] == metrics["run"]["map_inference"]
    assert "vertex_window" in card["test_inference"]["generator"]
    logs = []
    # A fresh data root: with every model shipped, only the test split is generated.
    with_shipped = config.with_table("benchmark", checkpoints=str(shipped), data_root=str(tmp_path / "data"))
    again = run_benchmark(with_shipped, tmp_path / "run", seed=0, config_path=str(QUICK), log=logs.append)
    assert any("using the shipped checkpoint" in line for line in logs)
    assert not any(line.startswith("[train-") and "running" in line for line in logs)
    assert again["forecasting"] == metrics["forecasting"] and again["map"] == metrics["map"]
    # --keep re-ships the models the run used with their training record, refreshing test metrics only
    trained = json.loads((shipped / "forecast-gt.json").read_text())
    keep = [item for name in ("map", "none", "gt", "pred") for item in ("--keep", name)]
    done = ship("--run", tmp_path / "run", "--out", shipped, *keep)
    assert done.returncode == 0, done.stderr
    kept = json.loads((shipped / "forecast-gt.json").read_text())
    assert kept["training"] == trained["training"] and kept["test_metrics"] == again["forecasting"]["gt"]
    (shipped / "forecast-none.pt").write_bytes((shipped / "forecast-none.pt").read_bytes() + b"\0")
    done = ship("--run", tmp_path / "run", "--out", shipped, *keep)
    assert done.returncode != 0 and "--keep none: the run did not use" in done.stderr
    (shipped / "forecast-none.pt").write_bytes((shipped / "forecast-none.pt").read_bytes()[:-1])
    # A training run's model that the benchmark run did not score would take another model's metrics.
    other_run = tmp_path / "other-gt"
    shutil.copytree(out / "forecast-gt", other_run)
    shutil.copyfile(out / "run.json", other_run / "run.json")
    (other_run / "model.pt").write_bytes((other_run / "model.pt").read_bytes() + b"\0")
    done = ship("--run", out, "--out", tmp_path / "refused", "--forecast-run", f"gt={other_run}")
    assert done.returncode != 0 and "the run did not use" in done.stderr
    manifest = json.loads((Path(again["run"]["data"]) / "manifest.json").read_text())
    assert manifest["generated_splits"] == ["test"] and not (Path(again["run"]["data"]) / "train").exists()
    other = with_shipped.with_table("forecast_train", lr=0.001)
    from eval.provenance import card_matches, shipped_forecaster
    from eval.stages import Stages
    assert not card_matches(shipped / "forecast-gt.pt", other, "forecast")
    assert card_matches(shipped / "forecast-gt.pt", with_shipped, "forecast")
    # A card written before a field existed matches when the run leaves that field at its
    # default; a card naming a field the code does not know matches nothing.
    card_path = shipped / "forecast-gt.json"
    card = json.loads(card_path.read_text())
    older = json.loads(json.dumps(card))
    del older["config"]["forecast_model"]["velocity_anchor"]
    card_path.write_text(json.dumps(older))
    anchored = with_shipped.with_table("forecast_model", velocity_anchor=True)
    assert card_matches(shipped / "forecast-gt.pt", with_shipped, "forecast")
    assert not card_matches(shipped / "forecast-gt.pt", anchored, "forecast")
    older["config"]["forecast_model"]["lane_graph"] = True
    card_path.write_text(json.dumps(older))
    assert not card_matches(shipped / "forecast-gt.pt", with_shipped, "forecast")
    card_path.write_text(json.dumps(card))
    # The map aggregator's fields decide a map forecaster, not a no-map one (which has none).
    more_elements = with_shipped.with_table("forecast_model", max_polylines=40)
    assert not card_matches(shipped / "forecast-gt.pt", more_elements, "forecast", "gt")
    assert card_matches(shipped / "forecast-none.pt", more_elements, "forecast", "none")
    assert not card_matches(shipped / "forecast-none.pt", anchored, "forecast", "none")
    # Nor do the BEV attention's fields, of the model or of its training, decide one without it.
    bev_fields = with_shipped.with_table("forecast_model", bev_layers=2).with_table("forecast_train", bev_lr_scale=10.0)
    assert card_matches(shipped / "forecast-gt.pt", bev_fields, "forecast", "gt")
    assert not card_matches(shipped / "forecast-gt.pt", bev_fields, "forecast", "pred+bev")
    # A map model's inference settings are the run's to choose; what it learnt is not.
    detector = tables["map_model"].get("detector", {})
    lower = with_shipped.with_table("map_model", detector={**detector, "score_threshold": 0.02})
    wider = with_shipped.with_table("map_model", detector={**detector, "num_queries": 7})
    assert card_matches(shipped / "map.pt", lower, "map") and not card_matches(shipped / "map.pt", wider, "map")
    # The predicted-map forecaster is only reused with the map model whose predictions it learnt on.
    stages = Stages(tmp_path / "stages")
    assert shipped_forecaster("pred", with_shipped, stages, shipped / "map.pt") == shipped / "forecast-pred.pt"
    other_map = tmp_path / "other-map.pt"
    other_map.write_bytes((shipped / "map.pt").read_bytes() + b"\0")
    assert shipped_forecaster("pred", with_shipped, stages, other_map) is None
    assert shipped_forecaster("gt", with_shipped, stages, other_map) == shipped / "forecast-gt.pt"
    # Another mapper's maps (--pred-maps, no map checkpoint): no shipped model learnt on them.
    assert shipped_forecaster("pred", with_shipped, stages, None) is None
    # Extra sensor-free training scenes are part of what a no-map or GT-map forecaster learnt from.
    assert json.loads(card_path.read_text())["extra_training_scenes"] is None
    more_scenes = with_shipped.with_table("benchmark", forecast_extra_scenes=4)
    assert shipped_forecaster("gt", more_scenes, stages, shipped / "map.pt") is None
    card_path.write_text(json.dumps({**card, "extra_training_scenes": {"scenes": 4, "seed": 19, "manifest": "x"}}))
    assert shipped_forecaster("gt", more_scenes, stages, shipped / "map.pt") == shipped / "forecast-gt.pt"
    assert shipped_forecaster("gt", with_shipped, stages, shipped / "map.pt") is None
    card_path.write_text(json.dumps(card))


@pytest.mark.slow
def test_a_given_map_checkpoint_stands_in_for_training_one(quick_run, tmp_path):
    """benchmark.map_checkpoint: a map.pt trained elsewhere (e.g. under torchrun) is predicted
    with, and no map model is trained; one of another architecture is refused."""
    from eval.provenance import run_map
    from eval.stages import Stages
    from vmn.config import ConfigError

    config, _, out, metrics, _ = quick_run
    given = tmp_path / "trained-elsewhere.pt"
    shutil.copy(out / "map" / "map.pt", given)
    with_given = config.with_table("benchmark", map_checkpoint=str(given), closed_loop_episodes=0)
    logs = []
    again = run_benchmark(with_given, tmp_path / "run", seed=0, config_path=str(QUICK), log=logs.append)
    assert f"[train-map] using the given checkpoint {given}" in logs
    assert "[train-map] running" not in logs
    assert again["run"]["map_checkpoint"] == metrics["run"]["map_checkpoint"] and again["map"] == metrics["map"]
    wider = with_given.with_table("map_model", d_model=2 * config.map_model.d_model)
    with pytest.raises(ConfigError, match="trained with another \\[map_model\\] than this run's"):
        run_map(wider, Stages(tmp_path / "refused"))
    missing = with_given.with_table("benchmark", map_checkpoint=str(tmp_path / "nosuch.pt"))
    with pytest.raises(FileNotFoundError, match="benchmark.map_checkpoint .*nosuch.pt: no such file"):
        run_map(missing, Stages(tmp_path / "refused"))


def test_extra_forecaster_scenes_are_a_sensor_free_train_split():
    from eval.benchmark_config import BenchmarkConfig, extra_scenes_config

    config = RunConfig({"data": {"train_scenes": 8, "val_scenes": 2, "test_scenes": 2, "duration_s": 6.0},
                        "sensors": {"lidar_beams": 16}})
    extra = extra_scenes_config(config, 5)
    assert extra.table("data") == {"train_scenes": 5, "val_scenes": 0, "test_scenes": 0, "duration_s": 6.0}
    assert extra.table("sensors") == {"lidar_beams": 16, "cameras": False, "lidar": False}
    assert config.data.train_scenes == 8                       # the run's own config is untouched
    assert BenchmarkConfig().extra_scenes(3) is None
    assert BenchmarkConfig(forecast_extra_scenes=5, forecast_extra_seed=19).extra_scenes(3) == {"scenes": 5, "seed": 22}
    with pytest.raises(ValueError, match="forecast_extra_scenes"):
        BenchmarkConfig(forecast_extra_scenes=-1)


@pytest.mark.slow
def test_the_run_records_its_test_split_fingerprint_from_the_bytes(quick_run):
    from vmn.datasets.synthetic import split_fingerprint

    _, _, out, metrics, _ = quick_run
    assert metrics["run"]["test_data"] == split_fingerprint(Path(metrics["run"]["data"]), "test")


@pytest.mark.slow
def test_the_map_ablation_script_trains_each_variant_and_resumes(quick_run, tmp_path):
    import subprocess
    import sys

    data = Path(quick_run[3]["run"]["data"])
    out = tmp_path / "ablation"
    command = [sys.executable, str(ROOT / "scripts" / "map_ablation.py"), "--study", "sampling",
               "--config", str(QUICK), "--data", str(data), "--out", str(out), "--set", "map_train.epochs=1",
               "--set", "map_train.decay_epochs=[]", "--threads", "1"]
    first = subprocess.run(command, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    for variant in ("curvature", "fixed"):
        recorded = json.loads((out / variant / "run.json").read_text())["config"]
        assert recorded["map_model"]["generator"]["sampling"] == variant
        assert recorded["map_train"]["epochs"] == 1
    rows = [line for line in (out / "table.md").read_text().splitlines() if line.startswith("| ")]
    assert [row.split(" | ")[0] for row in rows[1:]] == ["| curvature", "| fixed"]
    stamp, text = (out / "fixed" / "map.pt").stat().st_mtime_ns, (out / "table.md").read_text()
    again = subprocess.run(command, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert (out / "fixed" / "map.pt").stat().st_mtime_ns == stamp  # nothing retrained
    assert (out / "table.md").read_text() == text and text in again.stdout


@pytest.mark.slow
def test_a_warm_started_pred_forecaster_begins_from_the_runs_gt_one(quick_run, tmp_path):
    """``[forecast_pred] init = "gt"``: the predicted-map forecaster starts from the GT-map one
    with its own [forecast_train] fields; its file and card record which model it began from,
    and a shipped one is reused only beside that very GT-map model."""

    from eval.benchmark_config import pred_forecast_setup
    from eval.provenance import shipped_forecaster
    from eval.stages import Stages
    from forecasting.checkpoint import load
    from vmn.io import file_hash

    config, _, out, metrics, _ = quick_run
    warm = config.with_tables(forecast_pred={"init": "gt", "train": {"epochs": 1, "lr": 0.0005}})
    run = tmp_path / "run"
    result, logs, ran = rerun(warm, out, run)
    assert ran == ["[train-forecast-pred] running"]          # the rest is reused
    assert any("starting afresh" in line for line in logs)     # not resumed from the scratch model's files
    gt_hash = metrics["run"]["forecasters"]["gt"]
    assert result["run"]["forecasters"]["gt"] == gt_hash != result["run"]["forecasters"]["pred"]
    model = load(run / "forecast-pred" / "model.pt")
    assert model["meta"]["init_from"] == gt_hash
    assert len((run / "forecast-pred" / "log.jsonl").read_text().splitlines()) == 1   # its own epochs
    assert load(out / "forecast-pred" / "model.pt")["meta"]["init_from"] is None
    assert result["run"]["forecast_pred"] == warm.table("forecast_pred")
    assert metrics["run"]["forecast_pred"] == {"init": "scratch", "train": {}}
    assert "began from the ground-truth-map one" in (run / "report.md").read_text()
    assert "began from" not in (out / "report.md").read_text()

    shipped = tmp_path / "shipped"
    done = ship_checkpoints("--run", run, "--out", shipped)
    assert done.returncode == 0, done.stderr
    card = json.loads((shipped / "forecast-pred.json").read_text())
    assert card["init_from"] == gt_hash and card["config"]["forecast_train"]["epochs"] == 1
    assert json.loads((shipped / "forecast-gt.json").read_text())["init_from"] is None
    # A pred model that began from another GT-map model than the run's would never be reused.
    from forecasting.checkpoint import save

    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    save(moved / "forecast-pred" / "model.pt", {**model, "meta": {**model["meta"], "init_from": "0123456789abcdef"}})
    scored = json.loads((moved / "metrics.json").read_text())
    scored["run"]["forecasters"]["pred"] = file_hash(moved / "forecast-pred" / "model.pt")   # as if the run scored it
    (moved / "metrics.json").write_text(json.dumps(scored))
    refused = ship_checkpoints("--run", moved, "--out", tmp_path / "refused")
    assert refused.returncode != 0 and "not from the GT-map forecaster the run used" in refused.stderr
    stages = Stages(tmp_path / "stages")
    map_pt = shipped / "map.pt"
    warm, config = (c.with_table("benchmark", checkpoints=str(shipped)) for c in (warm, config))
    assert pred_forecast_setup(warm)[0].table("forecast_train") == {**config.table("forecast_train"), "epochs": 1,
                                                                    "lr": 0.0005}
    assert shipped_forecaster("pred", warm, stages, map_pt) == shipped / "forecast-pred.pt"
    assert shipped_forecaster("pred", config, stages, map_pt) is None        # a scratch run's pred
    other_schedule = warm.with_table("forecast_pred", train={"epochs": 1})
    assert shipped_forecaster("pred", other_schedule, stages, map_pt) is None      # other pred epochs / lr
    gt_file = shipped / "forecast-gt.pt"
    gt_file.write_bytes(gt_file.read_bytes() + b"\0")   # another GT-map model than the one it began from
    assert shipped_forecaster("gt", warm, stages, map_pt) == gt_file
    assert shipped_forecaster("pred", warm, stages, map_pt) is None
    other_gt = warm.with_table("forecast_train", lr=0.01)
    assert shipped_forecaster("pred", other_gt, stages, map_pt) is None      # the GT model is retrained


def retrain_forecasters(config, finished, folder) -> tuple[dict, list[str]]:
    """``config`` run in a copy (``folder``) of the ``finished`` run's folder without its
    forecasters: they train again, the rest is reused. Returns the metrics and the lines this
    process logged (a forked worker's lines go to its own copy of the list)."""
    shutil.copytree(finished, folder)
    for source in ("none", "gt", "pred"):
        shutil.rmtree(folder / f"forecast-{source}")
        (folder / "stages" / f"train-forecast-{source}.json").unlink()
    logs = []
    return run_benchmark(config, folder, seed=0, config_path=str(QUICK), log=logs.append), logs


@pytest.mark.slow
def test_two_workers_train_the_forecasters_side_by_side_into_the_same_files(quick_run, tmp_path):
    """``benchmark.workers = 2``: the no-map and GT-map forecasters train in two processes at once,
    then the predicted-map one; each file is the same bytes as the one-process run's, the numbers
    are the same, and the stages' timings come back from the workers. With extra sensor-free
    scenes, those are generated once, before the two trainings."""
    config, root, out, metrics, _ = quick_run
    two = config.with_table("benchmark", workers=2)
    result, logs = retrain_forecasters(two, out, tmp_path / "two")
    for source in ("none", "gt", "pred"):
        model = f"forecast-{source}/model.pt"
        assert (tmp_path / "two" / model).read_bytes() == (out / model).read_bytes()
        assert result["timings"][f"train-forecast-{source}"] > 0
    assert result["forecasting"] == metrics["forecasting"]
    assert result["closed_loop"] == metrics["closed_loop"]
    assert "[train-forecast-pred] running" in logs and "[train-forecast-gt] running" not in logs   # in a worker

    extra = {"forecast_extra_scenes": 2, "closed_loop_episodes": 0}
    two, logs = retrain_forecasters(two.with_table("benchmark", **extra), out, tmp_path / "two-extra")
    assert "[generate-extra] running" in logs    # here, not in each worker
    one, _ = retrain_forecasters(config.with_table("benchmark", **extra), out, tmp_path / "one-extra")
    for source in ("none", "gt"):
        model = f"forecast-{source}/model.pt"
        assert (tmp_path / "two-extra" / model).read_bytes() == (tmp_path / "one-extra" / model).read_bytes()
        assert (tmp_path / "two-extra" / model).read_bytes() != (out / model).read_bytes()   # more scenes learnt
    assert two["forecasting"] == one["forecasting"]


@pytest.mark.slow
def test_the_score_ablation_adds_a_forecaster_on_maps_without_scores(quick_run, tmp_path):
    """``benchmark.score_ablation``: a fourth forecaster, pred-noscore, trained and scored on the
    run's predicted maps with every score 1; the report pairs it with pred, and it ships and is
    reused like pred (beside the map model whose maps it learnt on)."""
    from eval.provenance import shipped_forecaster
    from eval.stages import Stages

    config, _, out, metrics, _ = quick_run
    ablation = config.with_table("benchmark", score_ablation=True)
    run = tmp_path / "run"
    result, _, ran = rerun(ablation, out, run)
    assert ran == ["[train-forecast-pred-noscore] running"]          # the rest is reused
    forecasters = result["run"]["forecasters"]
    assert list(forecasters) == ["none", "gt", "pred", "pred-noscore"]
    assert forecasters["pred-noscore"] != forecasters["pred"]
    assert result["forecasting"]["pred"] == metrics["forecasting"]["pred"]    # the same pred model, same maps
    assert result["forecasting"]["pred-noscore"]["num_samples"] == metrics["forecasting"]["pred"]["num_samples"]
    pair = result["paired"]["pred_vs_pred-noscore"]["minFDE"]
    difference = result["forecasting"]["pred"]["minFDE"] - result["forecasting"]["pred-noscore"]["minFDE"]
    assert pair["mean_diff"] == pytest.approx(difference, abs=1e-9)
    assert "pred_vs_pred-noscore" not in metrics["paired"]
    assert result["protocol"]["settings"]["pred-noscore"] == result["protocol"]["settings"]["pred"]
    report = (run / "report.md").read_text()
    assert "| + predicted map, scores set to 1 |" in report and "| pred vs pred-noscore | minFDE |" in report
    assert "The mapper's confidences (instance and vertex scores)" in report
    assert "The mapper's confidences" not in (out / "report.md").read_text()

    shipped = tmp_path / "shipped"
    done = ship_checkpoints("--run", run, "--out", shipped)
    assert done.returncode == 0, done.stderr
    card = json.loads((shipped / "forecast-pred-noscore.json").read_text())
    assert card["map_checkpoint"] == result["run"]["map_checkpoint"] and card["extra_training_scenes"] is None
    stages, map_pt = Stages(tmp_path / "stages"), shipped / "map.pt"
    ablation = ablation.with_table("benchmark", checkpoints=str(shipped))
    assert shipped_forecaster("pred-noscore", ablation, stages, map_pt) == shipped / "forecast-pred-noscore.pt"
    other_map = tmp_path / "other-map.pt"
    other_map.write_bytes(map_pt.read_bytes() + b"\0")
    assert shipped_forecaster("pred-noscore", ablation, stages, other_map) is None   # learnt on other maps
    without = ship_checkpoints("--run", out, "--out", tmp_path / "three")
    assert without.returncode == 0 and not (tmp_path / "three" / "forecast-pred-noscore.pt").exists()


@pytest.mark.slow
def test_the_bev_settings_add_two_forecasters_on_the_mappers_bev_features(quick_run, tmp_path):
    """``benchmark.bev_settings``: predict-map also writes the BEV features, the same maps come out,
    pred+bev and bev train (the rest is reused) and are scored on the same agents; the report
    pairs them with pred and with no map, and names the best way to consume the mapper."""
    from eval.provenance import shipped_forecaster
    from eval.stages import Stages
    from vmn.model.bev_features import BevFeatures

    config, _, out, metrics, _ = quick_run
    with_bev = config.with_table("benchmark", bev_settings=True)
    run = tmp_path / "run"
    result, logs, ran = rerun(with_bev, out, run)
    assert ran == ["[train-forecast-pred+bev] running", "[train-forecast-bev] running"]
    assert (run / "maps" / "pred-test.jsonl").read_bytes() == (out / "maps" / "pred-test.jsonl").read_bytes()
    features = BevFeatures(run / "maps" / "bev-test")
    assert len(features.rows) == len(read_maps(run / "maps" / "pred-test.jsonl"))
    assert list(result["run"]["forecasters"]) == ["none", "gt", "pred", "pred+bev", "bev"]
    for name in ("none", "gt", "pred"):
        assert result["forecasting"][name] == metrics["forecasting"][name]
    assert result["forecasting"]["bev"]["num_samples"] == metrics["forecasting"]["pred"]["num_samples"]
    pair = result["paired"]["pred+bev_vs_pred"]["minFDE"]
    difference = result["forecasting"]["pred+bev"]["minFDE"] - result["forecasting"]["pred"]["minFDE"]
    assert pair["mean_diff"] == pytest.approx(difference, abs=1e-9)
    assert set(result["gap_closure_bev"]) == {"pred+bev", "bev"} and "gap_closure_bev" not in metrics
    settings = result["protocol"]["settings"]
    assert settings["bev"] == [] and settings["pred+bev"] == settings["pred"]   # bev has no vector map
    report = (run / "report.md").read_text()
    assert "| + predicted map + the mapper's BEV features |" in report and "| pred+bev vs pred | minFDE |" in report
    assert "Of the ways to consume the mapper" in report and "Of the ways" not in (out / "report.md").read_text()
    stages = Stages(tmp_path / "stages")
    assert shipped_forecaster("bev", with_bev, stages, out / "map" / "map.pt") is None   # a run trains its own
    with pytest.raises(ValueError, match="come without the mapper's BEV features"):
        run_benchmark(with_bev, tmp_path / "given", seed=0, pred_maps=out / "maps" / "pred-test.jsonl",
                      config_path=str(QUICK), log=lambda line: None)


@pytest.mark.parametrize("table, message", [
    ({"init": "map"}, "forecast_pred.init: expected one of scratch, gt"),
    ({"train": {"epoch": 3}}, "unknown key 'epoch'"),
    ({"train": 3}, "forecast_pred.train: expected a table"),
    ({"warm": True}, "unknown key 'warm'"),
])
def test_a_bad_forecast_pred_table_is_refused(table, message):
    from eval.benchmark_config import pred_forecast_setup
    from vmn.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        pred_forecast_setup(RunConfig({"forecast_train": {}, "forecast_pred": table}))


def test_the_pred_forecaster_trains_like_the_others_by_default():
    from eval.benchmark_config import pred_forecast_setup

    config = load_config(QUICK)
    assert pred_forecast_setup(config) == (config, "scratch")


@pytest.mark.parametrize("workers", [0, -2, 1.5, "2"])
def test_a_bad_number_of_workers_is_refused(workers):
    from eval.benchmark_config import BenchmarkConfig
    from vmn.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match="benchmark.workers"):
        from_dict(BenchmarkConfig, {"workers": workers}, "benchmark")


@pytest.mark.parametrize("table, message", [
    ({"closed_loop_strengths": [0.5, 0.0]}, "closed_loop_strengths: expected strengths above 0"),
    ({"device": "tpu"}, "benchmark.device: expected cpu, cuda"),
])
def test_bad_benchmark_settings_are_refused_when_the_config_is_read(table, message):
    """Before any stage runs: a closed-loop strength of 0 used to fail only after all the training."""
    from eval.benchmark_config import BenchmarkConfig
    from vmn.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=message):
        from_dict(BenchmarkConfig, table, "benchmark")


@pytest.mark.slow
def test_every_forecaster_of_a_run_records_the_protocols_classes(quick_run):
    from forecasting.checkpoint import load

    _, _, out, _, _ = quick_run
    for source in ("gt", "pred"):
        config = load(out / f"forecast-{source}" / "model.pt")["meta"]["model_config"]
        assert (tuple(config["map_classes"]), config["lane_centres"]) == (("ped_crossing", "divider", "boundary"),
                                                                           "derived")


@pytest.mark.parametrize("benchmark, message", [
    ({"map_classes": ["lane"]}, "benchmark.map_classes: unknown class 'lane'; expected a protocol"),
    ({"map_classes": []}, "benchmark.map_classes: an empty class set"),
    ({"map_classes": "lanes"}, "benchmark.map_classes: the map model predicts ped_crossing, divider, boundary, "
                               "not 'centerline'"),
])
def test_a_class_set_the_map_model_cannot_produce_is_refused_before_any_stage(tmp_path, benchmark, message):
    config = load_config(QUICK).with_table("benchmark", **benchmark, data_root=str(tmp_path / "data"))
    with pytest.raises(ValueError, match=message):
        run_benchmark(config, tmp_path / "run", log=lambda _: None)
    assert not (tmp_path / "data").exists()


def test_a_forecaster_class_set_other_than_the_protocols_is_refused(tmp_path):
    config = load_config(QUICK).with_table("forecast_model", map_classes="lanes")
    with pytest.raises(ValueError, match="forecast_model.map_classes: a benchmark run's forecasters read the "
                                         "protocol's classes"):
        run_benchmark(config, tmp_path / "run", log=lambda _: None)


@pytest.mark.slow
def test_pred_maps_that_never_draw_a_class_of_the_protocol_are_refused(quick_run, perfect_maps, tmp_path):
    from vmn.types import VectorMap

    path, gt = perfect_maps
    no_crossings = [VectorMap(m.frame_id, [e for e in m.elements if e.label != "ped_crossing"], m.window) for m in gt]
    write_maps(tmp_path / "no-crossings.jsonl", no_crossings)
    with pytest.raises(ValueError, match="no element of class 'ped_crossing' in any frame"):
        run_benchmark(quick_run[0], tmp_path / "run", pred_maps=tmp_path / "no-crossings.jsonl", log=lambda _: None)


def test_a_shipped_forecaster_is_reused_only_for_its_own_class_set(tmp_path):
    """A card trained on the four-class ground truth does not stand in for the paper protocol's
    forecaster; the no-map model, which reads no map, matches either way."""
    from eval.map_protocol import with_protocol
    from eval.provenance import card_matches, model_tables
    from vmn.types import LABELS, MAP_CLASSES

    config = load_config(QUICK).with_table("forecast_model", lane_centres="none")
    four = with_protocol(config, LABELS)
    for source in ("gt", "none"):
        (tmp_path / f"{source}.pt").write_bytes(b"")
        (tmp_path / f"{source}.json").write_text(json.dumps({"config": model_tables(four, "forecast")}))
    paper = with_protocol(config, MAP_CLASSES)
    assert card_matches(tmp_path / "gt.pt", four, "forecast", "gt")
    assert not card_matches(tmp_path / "gt.pt", paper, "forecast", "gt")
    assert card_matches(tmp_path / "none.pt", paper, "forecast", "none")


def test_the_bev_fields_decide_only_the_cards_of_bev_forecasters(tmp_path):
    """A forecaster without BEV attention matches whatever the BEV fields say; one with it does not."""
    from eval.provenance import card_matches, model_tables

    config = load_config(QUICK)
    for source in ("gt", "pred+bev"):
        (tmp_path / f"{source}.pt").write_bytes(b"")
        (tmp_path / f"{source}.json").write_text(json.dumps({"config": model_tables(config, "forecast")}))
    deeper = config.with_table("forecast_model", bev_layers=2)
    assert card_matches(tmp_path / "gt.pt", deeper, "forecast", "gt")
    assert card_matches(tmp_path / "pred+bev.pt", config, "forecast", "pred+bev")
    assert not card_matches(tmp_path / "pred+bev.pt", deeper, "forecast", "pred+bev")
