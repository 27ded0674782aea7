"""Copy the models a benchmark run trained into a checkpoint folder, each with its card.

    .venv/bin/python scripts/ship_checkpoints.py --run runs/default-train --out checkpoints/default \
        [--map-run runs/default-map] [--forecast-run none=runs/default-forecast-none ...]

``vmnbench run`` loads ``<benchmark.checkpoints>/map.pt`` and ``forecast-{none,gt,pred}.pt`` (and
``forecast-pred-noscore.pt`` with ``benchmark.score_ablation``)
instead of training them when each card (the ``.json`` beside it) records the same config
tables as the run. This script writes those cards from what produced the models, so nothing
in a card is typed by hand:

- ``config``: the tables the model was trained with (``map_model``/``map_train``, or
  ``forecast_model``/``forecast_train``/``forecast_data``), from the training run's
  ``run.json``, with every default filled in (``eval.provenance.model_tables``);
- ``data_manifest``: the hash of the benchmark dataset's ``manifest.json`` (the map card adds
  ``training_data_manifest_sha256``, the sha256 of the manifest it trained on, from its run,
  and ``extra_training_data``, the datasets ``train-map --extra-data`` added);
- ``command``, ``seed``, ``git_commit``: how it was trained (from the run's ``run.json``);
- ``training``: the training history (map) or log (forecasters);
- ``init_from``, ``schedule_changes`` (map): the model a warm start began from (its own
  card's command, history and metrics), and schedule edits made on ``--resume``;
- ``test_metrics``: the benchmark run's test-split numbers for that model (the map card adds
  ``test_inference``, the inference settings they were measured with: ``config`` holds the
  training run's);
- ``map_checkpoint``, ``map_inference`` (forecast-pred, forecast-pred-noscore): the hash of the map model whose
  predictions it trained on, and the inference settings (score threshold, decoding) they had;
- ``extra_training_scenes`` (forecasters): the sensor-free scenes ``benchmark.forecast_extra_scenes``
  added to the training split (scenes, seed, manifest hash), or None;
- ``init_from`` (forecasters): the file hash of the model a warm start began from (recorded
  in the model file itself), or None; the benchmark uses a warm-started ``pred`` model only
  when it began from the run's own GT-map forecaster (``[forecast_pred] init = "gt"``).

By default the map model comes from ``RUN/map`` and the forecasters from
``RUN/forecast-<source>``; ``--map-run`` and ``--forecast-run`` name runs of
``vmnbench train-map`` / ``vmnbench train-forecast`` instead (same config tables, same data).
Every model shipped must be the very file the benchmark run scored (``metrics.json`` records
each one's hash), since its card takes that run's test metrics.
``--keep NAME`` leaves a model that is already in ``--out`` where it is (the run must have used
that very file) and refreshes only its card's test metrics, so a model whose training run is gone
can still be re-shipped beside a new one.
"""
from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from eval.benchmark_config import pred_forecast_setup  # noqa: E402
from eval.provenance import model_tables  # noqa: E402
from eval.run_config import RunConfig  # noqa: E402
from forecasting.map_sources import PREDICTED_SOURCES  # noqa: E402
from vmn.io import file_hash, write_json  # noqa: E402

SOURCES = ("none", "gt", "pred", "pred-noscore")   # pred-noscore when the run had it (benchmark.score_ablation)


def _json(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"error: {path}: no such file")
    return json.loads(path.read_text())


def _copy(source: Path, target: Path) -> None:
    """Write then rename; ``source`` exists (``_check_scored`` ran first)."""
    partial = target.with_name(target.name + ".partial")
    shutil.copyfile(source, partial)
    partial.replace(target)


def _check_scored(name: str, model: Path, metrics: dict, what: str) -> None:
    """Stop unless the run scored this very file: the card takes the run's test metrics."""
    used = metrics["run"]["map_checkpoint"] if name == "map" else metrics["run"].get("forecasters", {}).get(name)
    if not model.is_file():
        raise SystemExit(f"error: {model}: no such file (did the run finish?)")
    if used is None or used != file_hash(model):
        raise SystemExit(f"error: {what}: the run did not use {model} (it used {used}), "
                         "so its test metrics are not this model's")


def ship_map(bench_run: Path, map_run: Path | None, metrics: dict, out: Path) -> None:
    run_dir = map_run or bench_run / "map"
    summary = _json(run_dir / "map.json")
    info = _json((map_run or bench_run) / "run.json")
    tables = model_tables(RunConfig(info["config"]), "map")
    if model_tables(RunConfig(summary["config"]), "map") != tables:   # defaults filled in on both sides
        raise SystemExit(f"error: {run_dir}/map.json: the model was trained with other tables than run.json records")
    card = {"model": "VectorMapNet", "config": tables, "seed": summary["seed"],
            "data_manifest": metrics["run"]["data_manifest"],
            "training_data_manifest_sha256": summary.get("data_manifest_sha256"),
            "extra_training_data": summary.get("extra_data", []),
            "command": info.get("command"), "git_commit": info.get("git_commit"), "training": summary["history"],
            "schedule_changes": summary.get("schedule_changes", []), "init_from": summary.get("init_from"),
            **_map_test_metrics(metrics)}
    _check_scored("map", run_dir / "map.pt", metrics, str(run_dir))
    _copy(run_dir / "map.pt", out / "map.pt")
    write_json(out / "map.json", card)


def _map_test_metrics(metrics: dict) -> dict:
    return {"test_metrics": {m: metrics["map"][m]["mAP"] for m in ("chamfer", "frechet")}
            | {f"{m}_per_class": {c: v["AP"] for c, v in metrics["map"][m]["per_class"].items()}
               for m in ("chamfer", "frechet")},
            "test_inference": metrics["run"].get("map_inference")}


def keep_model(name: str, metrics: dict, out: Path) -> None:
    """A model already in ``out`` that the run used: its card keeps how it was trained and takes
    the run's test metrics (a re-ship when only the run's inference settings or code changed)."""
    model = out / ("map.pt" if name == "map" else f"forecast-{name}.pt")
    card = _json(model.with_suffix(".json"))
    _check_scored(name, model, metrics, f"--keep {name}")
    card["data_manifest"] = metrics["run"]["data_manifest"]
    if name == "map":
        card.update(_map_test_metrics(metrics))
    else:
        if name in PREDICTED_SOURCES and (card.get("map_checkpoint"), card.get("map_inference")) != \
                (metrics["run"].get("map_checkpoint"), metrics["run"].get("map_inference")):
            raise SystemExit(f"error: --keep {name}: {model} learnt on another map model's or inference's maps")
        card["test_metrics"] = metrics["forecasting"][name]
    write_json(model.with_suffix(".json"), card)


def _extra_scenes(source: str, info: dict, forecast_run: Path | None) -> dict | None:
    """The sensor-free scenes a forecaster also trained on, {"scenes", "seed", "manifest"}, or None:
    a benchmark run's ``benchmark.forecast_extra_scenes``, or the one ``--extra-data`` dataset of a
    ``vmnbench train-forecast`` run (read off the command its ``run.json`` records)."""
    if forecast_run is None:
        if source in PREDICTED_SOURCES:   # learns on the run's own scenes only
            return None
        bench = RunConfig(info["config"]).benchmark
        return bench.extra_scenes(info.get("seed") or 0)
    options = argparse.ArgumentParser(add_help=False)
    options.add_argument("--extra-data", action="append", default=[])
    roots = options.parse_known_args(shlex.split(info.get("command") or "")[2:])[0].extra_data
    if not roots:
        return None
    if len(roots) > 1:
        raise SystemExit(f"error: {forecast_run}: trained with {len(roots)} --extra-data datasets; a card records one "
                         f"(benchmark.forecast_extra_scenes)")
    manifest_path = Path(roots[0]) / "manifest.json"
    manifest = _json(manifest_path)
    data = manifest["config"]["data"]
    if data.get("val_scenes") or data.get("test_scenes"):
        raise SystemExit(f"error: {roots[0]}: the extra scenes of benchmark.forecast_extra_scenes are a train split "
                         f"alone (val_scenes = test_scenes = 0)")
    return {"scenes": data["train_scenes"], "seed": manifest["seed"], "manifest": file_hash(manifest_path)}


def ship_forecaster(source: str, bench_run: Path, forecast_run: Path | None, metrics: dict, out: Path) -> None:
    from forecasting.checkpoint import load

    run_dir = forecast_run or bench_run / f"forecast-{source}"
    info = _json((forecast_run or bench_run) / "run.json")
    config = RunConfig(info["config"])
    if source in PREDICTED_SOURCES and forecast_run is None:   # the benchmark trained it with [forecast_pred]
        config, _ = pred_forecast_setup(config)
    log_path = run_dir / "log.jsonl"
    log = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.is_file() else []
    _check_scored(source, run_dir / "model.pt", metrics, str(run_dir))
    init_from = load(run_dir / "model.pt")["meta"].get("init_from")
    if init_from is not None and init_from != metrics["run"]["forecasters"].get("gt"):
        raise SystemExit(f"error: {run_dir}/model.pt began from model {init_from}, not from the GT-map forecaster "
                         f"the run used ({metrics['run']['forecasters'].get('gt')}): no run would reuse it")
    card = {"model": f"forecaster, map source {source}", "config": model_tables(config, "forecast"),
            "seed": info.get("seed"), "data_manifest": metrics["run"]["data_manifest"],
            "command": info.get("command"), "git_commit": info.get("git_commit"), "training": log,
            "init_from": init_from, "test_metrics": metrics["forecasting"][source],
            "extra_training_scenes": _extra_scenes(source, info, forecast_run)}
    if source in PREDICTED_SOURCES:  # the map model whose predictions it trained on (eval.benchmark checks it)
        card["map_checkpoint"] = metrics["run"].get("map_checkpoint")
        card["map_inference"] = metrics["run"].get("map_inference")
    _copy(run_dir / "model.pt", out / f"forecast-{source}.pt")
    write_json(out / f"forecast-{source}.json", card)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path, help="a finished `vmnbench run` folder (metrics.json)")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint folder to write")
    parser.add_argument("--map-run", type=Path, help="a `vmnbench train-map` run folder, instead of RUN/map")
    parser.add_argument("--forecast-run", action="append", default=[], metavar="SOURCE=DIR",
                        help="a `vmnbench train-forecast` run folder for one source (repeatable)")
    parser.add_argument("--keep", action="append", default=[], choices=("map", *SOURCES),
                        help="a model already in --out that the run used: keep it and its card's training "
                             "record, refresh its test metrics (repeatable)")
    args = parser.parse_args(argv)
    forecast_runs = {}
    for item in args.forecast_run:
        source, _, folder = item.partition("=")
        if source not in SOURCES or not folder:
            raise SystemExit(f"error: --forecast-run {item!r}: expected SOURCE=DIR with SOURCE in {SOURCES}")
        forecast_runs[source] = Path(folder)
    metrics = _json(args.run / "metrics.json")
    args.out.mkdir(parents=True, exist_ok=True)
    run_sources = [s for s in SOURCES if s in metrics["run"].get("forecasters", {}) or s != "pred-noscore"]
    for name in ("map", *run_sources):
        if name in args.keep:
            keep_model(name, metrics, args.out)
        elif name == "map":
            ship_map(args.run, args.map_run, metrics, args.out)
        else:
            ship_forecaster(name, args.run, forecast_runs.get(name), metrics, args.out)
    print(f"wrote {args.out}: map.pt and forecast-{{{','.join(run_sources)}}}.pt with their cards")
    return 0


if __name__ == "__main__":
    sys.exit(main())
