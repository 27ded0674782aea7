"""``vmnbench run``: one config in, the downstream verdict on a map model out.

Stages (each skipped when its inputs have not changed, see ``eval/stages.py``):

1. ``generate``: the synthetic dataset, cached under ``benchmark.data_root`` by the
   hash of its config and seed;
2. ``train-map``: VectorMapNet, unless ``benchmark.checkpoints`` holds a ``map.pt``
   trained for this map config, or ``--pred-maps`` brings another model's maps;
3. ``predict-map``: predicted maps for every split (``maps/pred-<split>.jsonl``), and with
   ``benchmark.bev_settings`` the map model's BEV features from the same pass (``maps/bev-<split>/``);
4. ``train-forecast-<source>``: one forecaster per map setting (or the shipped one), those that
   begin from nothing side by side (``eval/forecaster_stages.py``);
5. ``evaluate``: map AP; every forecaster and the constant-velocity / turn-rate
   baselines on the *same* test samples; paired comparisons; gap closure; the
   sensitivity sweep (the ground-truth-map forecaster fed perturbed maps; ``eval/sensitivity.py``);
6. ``closed-loop`` (when ``benchmark.closed_loop_episodes`` > 0; ``eval/closed_loop_settings.py``);
7. ``metrics.json``, ``report.md`` and ``figures/``.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from eval import figures
from eval.benchmark_config import extra_scenes_config
from eval.closed_loop_settings import closed_loop_sensitivity, closed_loop_settings
from eval.config import write_run_info
from eval.forecaster_stages import ForecasterInputs, forecaster_checkpoints
from eval.map_protocol import check_given_classes, protocol_classes, protocol_summary, with_protocol
from eval.provenance import map_inference, model_tables, run_map, shipped_forecaster
from eval.realdata import real_data_report
from eval.report import render_report
from eval.run_config import RunConfig
from eval.run_context import RunContext
from eval.sensitivity import sensitivity_sweep
from eval.stages import Stages, key_hash
from eval.stats import gap_closure
from forecasting.baselines import BASELINES
from forecasting.bev_tokens import with_bev
from forecasting.evaluate import score
from forecasting.frames_io import load_split
from forecasting.inference import load_model as load_forecaster
from forecasting.map_sources import PREDICTED_SOURCES, NoMap, forecaster_source, reads_bev
from forecasting.metrics import forecast_errors
from forecasting.samples import extract_samples, with_maps
from sim.dataset import generate_dataset
from sim.dispatch import kernels, worker_environment
from vmn.consistency import temporal_consistency
from vmn.datasets import open_dataset
from vmn.datasets.synthetic import split_fingerprint
from vmn.io import atomic_output, file_hash, read_maps, write_json, write_maps
from vmn.metrics import map_ap
from vmn.model.bev_features import BevFeatures, BevFeatureWriter
from vmn.model.checkpoint import load_model as load_map_model
from vmn.model.predict import predict_frames
from vmn.model.train import train as train_map_model
from vmn.parallel import use_executor
from vmn.protocol import keep_classes
from vmn.range_ap import map_ap_by_range
from vmn.stats import paired_comparison

MAP_TRAIN_THREADS = 2   # torch CPU threads of a run's map-model training (see _map_checkpoint)

METRICS_SCHEMA_VERSION = 1
SPLITS = ("train", "val", "test")
# (name, baseline, setting): the paired differences setting - baseline; a pair with a setting the run
# lacks is left out.
PAIRED = (("pred_vs_none", "none", "pred"), ("gt_vs_none", "none", "gt"), ("pred_vs_gt", "gt", "pred"),
          ("pred_vs_pred-noscore", "pred-noscore", "pred"), ("pred+bev_vs_pred", "pred", "pred+bev"),
          ("pred+bev_vs_none", "none", "pred+bev"), ("bev_vs_none", "none", "bev"))
# The settings whose gap closure (traj - setting) / (traj - gt) the run reports beside pred's.
BEV_GAP_SETTINGS = ("pred+bev", "bev")
GAP_METRICS = ("minADE", "minFDE", "MR")


def run_benchmark(config: RunConfig, out_dir: str | Path, seed: int = 0, retrain: bool = False,
                  pred_maps: str | Path | list | None = None, config_path: str | None = None,
                  log=print, command: str | None = None) -> dict:
    """Run every stage and return the metrics written to ``out_dir/metrics.json``.

    ``command`` is the command line that asked for the run, for ``run.json`` (by default
    ``vmnbench run --config <config_path>``).

    The stages' work runs on ``benchmark.executor`` (``vmn/parallel.py``): local processes or Ray
    tasks, with the same files and numbers."""
    bench = config.benchmark
    # Ray tasks compute under this process's SIMD dispatch, as its forked workers do (sim/dispatch.py).
    with use_executor(bench.executor, bench.ray_address, env=worker_environment()):
        return _run_benchmark(config, out_dir, seed, retrain, pred_maps, config_path, log, command)


def _run_benchmark(config: RunConfig, out_dir: str | Path, seed: int, retrain: bool, pred_maps,
                   config_path: str | None, log, command: str | None) -> dict:
    out_dir = Path(out_dir)
    bench = config.benchmark
    classes = protocol_classes(config, pred_maps)
    config = with_protocol(config, classes)
    stages = Stages(out_dir, force=retrain, log=log)
    run = RunContext(config, classes, seed, out_dir, stages, log)
    write_run_info(out_dir, config, seed, command or f"vmnbench run --config {config_path}")

    splits = _needed_splits(run, pred_maps)
    data_dir = _generate(run, splits)
    data_hash = file_hash(data_dir / "manifest.json")
    run = dataclasses.replace(run, data_dir=data_dir, data_hash=data_hash)
    pred_paths, map_pt = _predicted_maps(run, pred_maps)

    frames = {split: load_split(data_dir, split) for split in splits}
    gt_test = [keep_classes(f.gt_map, classes) for f in frames["test"]]
    given = read_maps(pred_paths["test"])   # a --pred-maps file holds every split: read it once
    if pred_maps is not None:
        check_given_classes(given, pred_paths["test"], classes)
    pred_test = [keep_classes(m, classes) for m in _maps_for(given, frames["test"], pred_paths["test"])]
    run_info = json.loads((out_dir / "run.json").read_text())
    metrics: dict = {"schema_version": METRICS_SCHEMA_VERSION,
                     "run": {"config_path": config_path, "seed": seed, "data": str(data_dir),
                             "data_manifest": data_hash, "test_data": split_fingerprint(data_dir, "test"),   # from the shard bytes
                             "pred_maps": _paths_text(pred_maps),
                             "map_checkpoint": file_hash(map_pt) if map_pt is not None else None,
                             "map_inference": map_inference(config) if map_pt is not None else None,
                             "forecast_pred": dataclasses.asdict(config.forecast_pred),
                             "git_commit": run_info["git_commit"], "vmnbench_version": run_info["vmnbench_version"],
                             "smoke_test": config.preset.smoke_test}}
    started = time.perf_counter()
    metrics["protocol"] = protocol_summary(config, classes)
    metrics["map"] = {m: map_ap(pred_test, gt_test, m, classes=classes) for m in ("chamfer", "frechet")}
    metrics["map_by_range"] = map_ap_by_range(pred_test, gt_test, ("chamfer", "frechet"), classes=classes)
    # Does the predicted map flicker from frame to frame? (the ground truth's own is the floor)
    metrics["consistency"] = temporal_consistency(pred_test, {f.frame_id: f.ego_pose for f in frames["test"]},
                                                  gt_test, classes=classes)

    forecaster_paths = forecaster_checkpoints(ForecasterInputs(run, frames, pred_paths, map_pt, _extra_frames(run)))
    metrics["run"]["forecasters"] = {source: file_hash(path) for source, path in forecaster_paths.items()}
    forecasters = {source: load_forecaster(path) for source, path in forecaster_paths.items()}
    forecasting, errors, test_samples = _evaluate_forecasters(run, forecasters, frames["test"], pred_paths)
    metrics["forecasting"] = forecasting
    metrics["gap_closure"] = {m: gap_closure(forecasting["none"][m], forecasting["pred"][m], forecasting["gt"][m])
                              for m in GAP_METRICS}
    bev_gap = {setting: {m: gap_closure(forecasting["none"][m], forecasting[setting][m], forecasting["gt"][m])
                         for m in GAP_METRICS} for setting in BEV_GAP_SETTINGS if setting in forecasting}
    if bev_gap:
        metrics["gap_closure_bev"] = bev_gap
    metrics["paired"] = {name: {m: paired_comparison(errors[a][m], errors[b][m], seed=seed)
                                for m in ("minADE", "minFDE", "MR")} for name, a, b in PAIRED if a in errors and b in errors}
    metrics["sensitivity"] = sensitivity_sweep(run, forecasters["gt"], frames["test"], test_samples["none"], gt_test)
    evaluate_seconds = time.perf_counter() - started
    if bench.closed_loop_episodes > 0:
        started = time.perf_counter()
        model_hashes = {"map": metrics["run"]["map_checkpoint"], **metrics["run"]["forecasters"]}
        metrics["closed_loop"], flicker = closed_loop_settings(run, forecasters, map_pt, model_hashes)
        if flicker is not None:
            metrics["closed_loop_flicker"] = flicker
        metrics["closed_loop_sensitivity"] = closed_loop_sensitivity(run, metrics["closed_loop"],
                                                                      metrics["sensitivity"], frames["test"], gt_test)
        stages.timings["closed-loop"] = time.perf_counter() - started
    stages.timings["evaluate"] = evaluate_seconds
    if bench.real_data:
        metrics["real_data"] = _real_data(run, map_pt)
    metrics["timings"] = {name: round(seconds, 1) for name, seconds in stages.timings.items()}

    figure_dir = out_dir / "figures"
    if figure_dir.exists():
        shutil.rmtree(figure_dir)
    figure_dir.mkdir(parents=True)
    figures.bev_maps([dataclasses.replace(f, gt_map=gt) for f, gt in zip(frames["test"][:bench.figure_frames], gt_test)],
                     pred_test, figure_dir)
    figures.forecasts_over_maps(test_samples, forecasters, frames["test"], pred_paths["test"], run.forecast_data,
                                figure_dir)
    figures.sensitivity_curves(metrics["sensitivity"], metrics["forecasting"], metrics["map"], figure_dir)
    write_json(out_dir / "metrics.json", metrics)
    with atomic_output(out_dir / "report.md") as handle:
        handle.write(render_report(metrics, out_dir))
    return metrics


def _real_data(run: RunContext, map_pt: Path | None) -> dict:
    """The real-data section (``eval/realdata.py``) on ``benchmark.real_data``'s Argoverse 2 logs."""
    key = {"root": str(Path(run.bench.real_data).resolve()), "seed": run.seed,
           "map": file_hash(map_pt) if map_pt is not None else None, **model_tables(run.config, "forecast")}
    run.stages.run("real-data", key, [run.out_dir / "real_data.json"],
                   lambda: real_data_report(run.bench.real_data, run.out_dir, run.config, map_pt, seed=run.seed))
    return json.loads((run.out_dir / "real_data.json").read_text())


def _needed_splits(run: RunContext, pred_maps) -> tuple[str, ...]:
    """("test",) when every model comes shipped or given (nothing to train), else all splits.

    The shipped or given map checkpoint stands in for the one this run would use, so that the
    shipped predicted-map forecaster is checked against it as ``shipped_forecaster`` does.
    """
    map_pt = None
    if pred_maps is None:
        map_pt = run_map(run.config, run.stages)
        if map_pt is None:
            return SPLITS
    if all(shipped_forecaster(source, run.config, run.stages, map_pt) for source in run.bench.forecast_settings):
        return ("test",)
    return SPLITS


def _generate(run: RunContext, splits: tuple[str, ...], stage: str = "generate") -> Path:
    """The dataset's directory, cached by ``run``'s data config and seed; only ``splits`` are
    generated (more are added to the same directory when a later run needs them)."""
    # The kernels: fixed and native ones make other scenes (sim/dispatch.py).
    key = {"data": run.config.table("data"), "sensors": run.config.table("sensors"), "seed": run.seed,
           "kernels": kernels()}
    data_dir = Path(run.bench.data_root) / f"synthetic-{key_hash(key)}"
    run.stages.run(stage, {**key, "splits": list(splits)}, [data_dir / "manifest.json"],
                   lambda: generate_dataset(run.config.tables, data_dir, seed=run.seed, workers=run.bench.workers,
                                            splits=splits))
    return data_dir


def _predicted_maps(run: RunContext, pred_maps) -> tuple[dict, Path | None]:
    """Paths of predicted maps per split (a given file holding all splits, or VectorMapNet's), and
    the VectorMapNet checkpoint (None with ``--pred-maps``). With ``benchmark.bev_settings`` the
    paths also name each predicted split's BEV feature folder, ``bev-<split>``."""
    if pred_maps is not None:
        if run.bench.bev_settings:
            raise ValueError("benchmark.bev_settings: maps given with --pred-maps come without the mapper's BEV "
                             "features; run the BEV settings on VectorMapNet's maps (no --pred-maps)")
        given = [Path(p) for p in ([pred_maps] if isinstance(pred_maps, (str, Path)) else pred_maps)]
        for path in given:
            if not path.is_file():
                raise FileNotFoundError(f"--pred-maps {path}: no such file")
        if len(given) == 1:
            return {split: given[0] for split in SPLITS}, None
        merged = run.out_dir / "maps" / "pred-given.jsonl"   # the shards of predict-map --shard, as one file
        write_maps(merged, read_maps(*given))
        return {split: merged for split in SPLITS}, None
    map_pt = _map_checkpoint(run)
    # Train and val maps only feed the training of the predicted-map forecaster: with a shipped
    # one, the test split is all there is to predict.
    predicted = [source for source in run.bench.forecast_settings if source in PREDICTED_SOURCES or reads_bev(source)]
    needed = ("test",) if all(shipped_forecaster(source, run.config, run.stages, map_pt)
                              for source in predicted) else SPLITS
    paths = {split: run.out_dir / "maps" / f"pred-{split}.jsonl" for split in needed}
    bev = run.bench.bev_settings
    if bev:
        paths.update({f"bev-{split}": run.out_dir / "maps" / f"bev-{split}" for split in needed})
    inference = run.config.map_model   # the run's score threshold and decoding
    device = run.bench.torch_device

    def predict():
        model = load_map_model(map_pt, inference=inference).to(device)
        workers = run.bench.workers if device.type == "cpu" else 1
        for split in needed:
            frames = open_dataset(run.data_dir, split)
            writer = BevFeatureWriter(paths[f"bev-{split}"], model, len(frames),
                                      checkpoint_sha256=hashlib.sha256(map_pt.read_bytes()).hexdigest()) if bev else None
            write_maps(paths[split], predict_frames(model, frames, progress=True, workers=workers, seed=run.seed,
                                                    bev_writer=writer))
            if writer is not None:
                writer.close()

    key = {"checkpoint": file_hash(map_pt), "data": run.data_hash, "splits": list(needed),
           "inference": map_inference(run.config)}
    if inference.generator.decoding == "top_p":
        key["seed"] = run.seed   # the maps are drawn with it
    outputs = [paths[split] for split in needed]
    if bev:   # a run without the BEV settings keeps the key and outputs it had before them
        key["bev_features"] = True
        outputs += [paths[f"bev-{split}"] / "bev.json" for split in needed]
    run.stages.run("predict-map", key, outputs, predict)
    return paths, map_pt


def _map_checkpoint(run: RunContext) -> Path:
    """The run's VectorMapNet: given, shipped for this map config, or trained here."""
    tables = {"map_model": run.config.table("map_model"), "map_train": run.config.table("map_train")}
    given = run_map(run.config, run.stages)
    if given is not None:
        run.log(f"[train-map] using the {'given' if run.bench.map_checkpoint else 'shipped'} checkpoint {given}")
        return given
    run_dir = run.out_dir / "map"

    def work():
        # A split of a reduction between threads changes its order, so the thread count is part
        # of what the training computes: fixed here, not the machine's core count or what an
        # earlier stage of this process left (a forecaster's training leaves 1).
        threads = torch.get_num_threads()
        torch.set_num_threads(MAP_TRAIN_THREADS)
        try:
            return train_map_model(run.config.map_model, run.config.map_train, open_dataset(run.data_dir, "train"),
                                   open_dataset(run.data_dir, "val"), run_dir, seed=run.seed, resume=True,
                                   device=run.bench.torch_device)
        finally:
            torch.set_num_threads(threads)

    run.stages.run("train-map", {**tables, "data": run.data_hash, "seed": run.seed}, [run_dir / "map.pt"], work,
                   work_dir=run_dir)
    return run_dir / "map.pt"


def _extra_frames(run: RunContext) -> Callable[[], list]:
    """The sensor-free train scenes of ``benchmark.forecast_extra_scenes`` for the no-map and
    GT-map forecasters, generated (or found) at the first call and kept for the next."""

    @functools.cache
    def frames() -> list:
        extra = run.bench.extra_scenes(run.seed)
        extra_run = dataclasses.replace(run, config=extra_scenes_config(run.config, extra["scenes"]), seed=extra["seed"])
        return load_split(_generate(extra_run, ("train",), stage="generate-extra"), "train")

    return frames


def _evaluate_forecasters(run: RunContext, forecasters: dict, test_frames: list, pred_paths: dict):
    """Every model and baseline on the same test samples (same frames, same agents)."""
    data_config, seed = run.forecast_data, run.seed
    pred_test_path = pred_paths["test"]
    results, errors, samples_by_source = {}, {}, {}
    # Cut once: every setting scores the same agents, only their maps differ.
    without_map = extract_samples(test_frames, NoMap(), data_config)
    gt = np.stack([s.future for s in without_map])
    # The BEV tokens do not depend on the map: read once per set of points, for every BEV setting.
    features, with_tokens = None, {}
    for source, model in forecasters.items():
        map_source = forecaster_source(model.model.config, source,
                                       pred_maps=pred_test_path if source in PREDICTED_SOURCES else None)
        cut = without_map
        if model.uses_bev:
            features = features or BevFeatures(pred_paths["bev-test"])
            model.check_bev(features.fingerprint)
            points = model.model.config.bev_points
            if points.tobytes() not in with_tokens:
                with_tokens[points.tobytes()] = with_bev(without_map, features, points)
            cut = with_tokens[points.tobytes()]
        samples = with_maps(cut, test_frames, map_source)
        samples_by_source[source] = samples
        trajs, probs = model.predict_samples(samples)
        results[source] = score(trajs, probs, gt, seed)
        errors[source] = forecast_errors(trajs, probs, gt)
    num_modes = run.config.forecast_model.num_modes
    baselines = {name: score(*baseline(without_map, num_modes, data_config.dt), gt, seed)
                 for name, baseline in BASELINES.items()}
    ordered = {**baselines, **results}
    for value in ordered.values():
        value["num_samples"] = len(without_map)
    return ordered, errors, samples_by_source


def _paths_text(paths) -> str | None:
    if not paths:
        return None
    return str(paths) if isinstance(paths, (str, Path)) else " ".join(str(p) for p in paths)


def _maps_for(maps, frames, path) -> list:
    """The maps of ``frames``, in their order (a --pred-maps file may hold other splits too)."""
    by_id = {m.frame_id: m for m in maps}
    missing = [f.frame_id for f in frames if f.frame_id not in by_id]
    if missing:
        raise ValueError(f"{path}: no predicted map for {len(missing)} test frames (first: {missing[0]!r})")
    return [by_id[f.frame_id] for f in frames]


