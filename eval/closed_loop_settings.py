"""The closed loop of ``vmnbench run``: the ground-truth, predicted, perturbed and no-map settings
driven on the same episodes, and the closed-loop score against the perturbed maps' mAP."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from eval.flicker import flicker_comparison, flicker_settings
from eval.run_context import RunContext
from eval.sensitivity import perturbed_quality
from eval.stats import spearman
from forecasting.map_sources import build_map_source
from sim.closedloop.progress import EpisodeLog, finished_episodes
from sim.closedloop.runner import run_closed_loop_settings
from vmn.config import ConfigError
from vmn.model.checkpoint import load_model as load_map_model


def closed_loop_sensitivity(run: RunContext, closed_loop: dict, sensitivity: dict, test_frames: list,
                             gt_test: list) -> dict:
    """Closed-loop score against map mAP over the perturbation levels (ground truth = level 0),
    with their Spearman correlation; a level's mAP is that of the same perturbation on the
    test split's maps (taken from the forecasting sweep when it has that level)."""
    bench = run.bench
    family = bench.closed_loop_perturbation
    swept = {point["strength"]: point["mAP"] for point in sensitivity["curves"].get(family, [])}
    points = [{"setting": "gt", "strength": 0.0, "mAP": 1.0, "score": closed_loop["gt"]["score"]}]
    for strength in bench.closed_loop_strengths:
        quality = swept.get(strength)
        if quality is None:
            source = build_map_source("perturbed", perturbation=family, strength=strength, seed=run.seed,
                                      classes=run.classes)
            quality = perturbed_quality(source, test_frames, gt_test, run.classes)
        name = f"{family}@{strength:g}"
        points.append({"setting": name, "strength": strength, "mAP": quality,
                       "score": closed_loop[name]["score"]})
    return {"perturbation": bench.closed_loop_perturbation, "points": points,
            "spearman_map_vs_score": spearman([p["mAP"] for p in points], [p["score"] for p in points])}


def closed_loop_settings(run: RunContext, forecasters: dict, map_pt: Path | None,
                         model_hashes: dict) -> tuple[dict, dict | None]:
    """gt, pred (VectorMapNet on live sensors), perturbed levels and none, on the same episodes,
    every map cut to the protocol's ``classes``: their summaries, and the coherent-vs-flickering
    comparison (``eval/flicker.py``; None when off). ``model_hashes``: the hashes of the map
    model and forecasters, which the episodes kept from an interrupted run must share."""
    config, bench, seed, classes = run.config, run.bench, run.seed, run.classes
    if "map_classes" in config.table("closed_loop") and config.closed_loop.map_classes != classes:
        raise ConfigError(f"closed_loop.map_classes: a benchmark run drives on the protocol's classes "
                          f"({', '.join(classes)}, benchmark.map_classes); leave it out")
    base = dataclasses.replace(config.closed_loop, map_classes=tuple(classes))
    planner = config.planner
    settings = {"gt": {"map_source": "gt"}, "none": {"map_source": "none"}}
    if map_pt is not None:
        settings["pred"] = {"map_source": "pred"}
    for strength in bench.closed_loop_strengths:
        settings[f"{bench.closed_loop_perturbation}@{strength:g}"] = {
            "map_source": "perturbed", "perturbation": bench.closed_loop_perturbation, "strength": strength}
    settings.update(flicker_settings(bench))   # the coherent-vs-flickering pair, when on
    map_model = None
    if map_pt is not None:
        map_model = load_map_model(map_pt, inference=config.map_model)
    runs = {}
    for name, overrides in settings.items():
        loop = dataclasses.replace(base, **overrides)
        runs[name] = (loop, forecasters["none"] if loop.map_source == "none" else
                      forecasters.get(loop.map_source, forecasters["gt"]))
    # Episodes go to disk as they end, so that a run interrupted in the closed loop drives only the
    # rest when run again (the file is removed once every episode is in).
    key = json.dumps({"settings": {name: dataclasses.asdict(loop) for name, (loop, _) in runs.items()},
                      "planner": dataclasses.asdict(planner), "episodes": bench.closed_loop_episodes,
                      "seed": seed, "models": model_hashes, "sensors": config.tables.get("sensors"),
                      "in_workers": bench.workers > 1}, sort_keys=True, default=str)
    progress_path = run.out_dir / "closed-loop.progress.jsonl"
    kept = finished_episodes(progress_path, key)
    done = {(record["setting"], record["result"]["seed"]): record["result"] for record in kept}
    with EpisodeLog(progress_path, key, kept) as progress:
        results = run_closed_loop_settings(runs, bench.closed_loop_episodes, seed, planner, map_model=map_model,
                                           sensors=config.sensors, workers=bench.workers,
                                           done=done, on_result=lambda name, result: progress.append(
                                               {"setting": name, "result": result}))
    progress_path.unlink()
    return {name: result["summary"] for name, result in results.items()}, flicker_comparison(bench, results, seed)
