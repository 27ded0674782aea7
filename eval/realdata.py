"""The real-data section: the suite's parts run on a folder of Argoverse 2 sensor logs.

``real_data_report(av2_root, out_dir, config, map_checkpoint=None)`` writes into
``out_dir``:

- ``figures/real/<log id>-<timestamp>.png``: a BEV figure of each LiDAR sweep (at
  most ``FIGURES_PER_LOG`` a log, evenly spaced) with its converted map on top;
- forecasting on the real tracks (``forecasting.datasets.av2.forecast_splits``: the last
  log by id is the test split, the others train, the last part of each train log
  is val): the forecaster trained with trajectories only and with the real
  ground-truth map, on ``REAL_EPOCHS`` epochs of the config's ``[forecast_train]``
  (everything else from the config), plus the constant-velocity baseline; the same
  models also score every motion-forecasting scenario under the root, if it has any;
- with a VectorMapNet checkpoint, its maps of the real sweeps scored with
  ``eval.metrics.map_ap`` against the converted maps, and a figure of both;
- ``real_data.md`` (the section a person reads) and ``real_data.json`` (the
  metrics dict the function returns).

The checkpoints are trained on the synthetic world, so the map numbers measure the
domain gap, not the model; the markdown says so next to them.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from eval.figures import COLOURS, bev_maps
from eval.metrics import map_ap
from eval.run_config import RunConfig
from forecasting.baselines import constant_velocity
from forecasting.datasets.av2 import find_scenarios, forecast_splits, scenario_splits
from forecasting.evaluate import score
from forecasting.inference import load_model as load_forecaster
from forecasting.map_sources import forecaster_source
from forecasting.model import ForecastModelConfig
from forecasting.samples import ForecastDataConfig, ForecastSample, extract_samples
from forecasting.train import ForecastTrainConfig, train
from vmn.datasets.av2 import find_logs, log_frames
from vmn.io import write_json
from vmn.types import Camera, Frame, Window

SCHEMA_VERSION = 1
FIGURES_PER_LOG = 4
REAL_EPOCHS = 20            # ~12 steps of 64 samples an epoch on the sample's 749 train samples
FORECAST_COLUMNS = ("minADE", "minFDE", "MR")
STATIONARY_M = 1.0          # a test agent whose future ends this close to where it is counts as stationary
FORECASTERS = {"none": "trajectories only, no map", "gt": "with the logs' ground-truth map"}


def real_data_report(av2_root: str | Path, out_dir: str | Path, config: RunConfig,
                     map_checkpoint: str | Path | None = None, seed: int = 0, epochs: int = REAL_EPOCHS,
                     progress: bool = False) -> dict:
    """Run the real-data section on ``av2_root``; returns the metrics dict (see the module docstring)."""
    from eval.map_protocol import protocol_classes, with_protocol

    av2_root, out_dir = Path(av2_root), Path(out_dir)
    classes = protocol_classes(config, None)
    config = with_protocol(config, classes)   # the forecasters read the protocol's classes, as in the benchmark
    logs = find_logs(av2_root)
    if not logs:
        raise ValueError(f"{av2_root}: no Argoverse 2 sensor logs (folders with annotations.feather "
                         "and city_SE3_egovehicle.feather)")
    train_config = config.with_table("forecast_train", epochs=epochs).forecast_train
    torch.set_num_threads(train_config.num_threads)
    timing = {}

    _stage(progress, f"[real-data] reading {len(logs)} sensor logs and drawing their sweeps")
    started = time.time()
    sweeps = {log.name: log_frames(log) for log in logs}
    figures = [sweep_figure(frame, out_dir / "figures" / "real")
               for frames in sweeps.values() for frame in _spread(frames, FIGURES_PER_LOG)]
    timing["figures_seconds"] = round(time.time() - started, 1)

    started = time.time()
    forecasting, split_info = real_forecasting(av2_root, out_dir, config, train_config, seed, progress)
    timing["forecasting_seconds"] = round(time.time() - started, 1)

    map_result = None
    if map_checkpoint is not None:
        _stage(progress, f"[real-data] VectorMapNet ({map_checkpoint}) on every sweep")
        started = time.time()
        map_result = real_map_quality(Path(map_checkpoint), logs, out_dir / "figures" / "real")
        timing["map_seconds"] = round(time.time() - started, 1)

    metrics = {"schema_version": SCHEMA_VERSION, "map_classes": list(classes), "data": {
        "root": str(av2_root), "logs": [log.name for log in logs],
        "sweeps": {name: len(frames) for name, frames in sweeps.items()},
        "lidar": lidar_summary([f for frames in sweeps.values() for f in frames]), **split_info},
        "forecasting": forecasting, "forecast_schedule": dataclasses.asdict(train_config),
        "map": map_result, "figures": [str(p.relative_to(out_dir)) for p in figures], "timing": timing}
    write_json(out_dir / "real_data.json", metrics)
    (out_dir / "real_data.md").write_text(render_real_data(metrics))
    return metrics


def _spread(frames: list[Frame], count: int) -> list[Frame]:
    """At most ``count`` frames, evenly spaced, first and last included."""
    if len(frames) <= count:
        return frames
    return [frames[i] for i in np.linspace(0, len(frames) - 1, count).round().astype(int)]


def sweep_figure(frame: Frame, folder: Path) -> Path:
    """BEV of one sweep: LiDAR returns in the window (grey by intensity) under the converted map."""
    folder.mkdir(parents=True, exist_ok=True)
    window = frame.gt_map.window
    points = frame.lidar[window.contains(frame.lidar[:, :2])]
    fig = Figure(figsize=(10, 5.4))
    ax = fig.subplots()
    # Bright paint is rare among the returns: draw them last so that they stay visible.
    order = np.argsort(points[:, 3])
    ax.scatter(points[order, 0], points[order, 1], s=0.3, c=points[order, 3], cmap="Greys", vmin=0.0, vmax=0.4)
    for element in frame.gt_map.elements:
        ax.plot(element.points[:, 0], element.points[:, 1], color=COLOURS[element.label], lw=1.4,
                label=element.label)
    handles = {label: handle for handle, label in zip(*ax.get_legend_handles_labels())}
    ax.legend(handles.values(), handles.keys(), loc="upper right", fontsize=8)
    ax.set_xlim(window.xmin, window.xmax)
    ax.set_ylim(window.ymin, window.ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(f"{frame.frame_id}: LiDAR (grey: intensity) and converted map")
    fig.tight_layout()
    path = folder / (frame.frame_id.replace("/", "-") + ".png")
    fig.savefig(path, dpi=90)
    return path


def lidar_summary(frames: list[Frame]) -> dict:
    """What the map model's LiDAR branch sees of these sweeps, for the domain-gap note."""
    inside = [f.lidar[f.gt_map.window.contains(f.lidar[:, :2])] for f in frames]
    points = np.concatenate(inside)
    return {"points_per_sweep": int(np.mean([len(f.lidar) for f in frames])),
            "points_in_window_per_sweep": int(np.mean([len(p) for p in inside])),
            "ground_z_p5": float(np.percentile(points[:, 2], 5)),
            "intensity_p50": float(np.percentile(points[:, 3], 50)),
            "intensity_p99": float(np.percentile(points[:, 3], 99))}


def real_forecasting(av2_root: Path, out_dir: Path, config: RunConfig, train_config: ForecastTrainConfig, seed: int,
                     progress: bool) -> tuple[dict, dict]:
    """Train on the train logs with no map and with the GT map, score both and CV on the test log."""
    data_config, model_config = config.forecast_data, config.forecast_model
    horizon_s = data_config.future_steps * data_config.dt
    frames = forecast_splits(av2_root, horizon_s=horizon_s)
    # Cut once with the GT map; trajectories-only samples are the same samples without it.
    # The log's map cut to the forecaster's class set, with the lane centres it derives (the protocol).
    gt_source = forecaster_source(model_config, "gt")
    with_map = {split: extract_samples(f, gt_source, data_config) for split, f in frames.items()}
    without_map = {split: [dataclasses.replace(s, ego_map=None) for s in samples]
                   for split, samples in with_map.items()}
    if not with_map["test"]:
        raise ValueError(f"{av2_root}: the test log has no forecasting samples")
    test = with_map["test"]
    gt = np.stack([s.future for s in test])
    results = {"cv": score(*constant_velocity(test, model_config.num_modes, data_config.dt), gt, seed)}
    scenarios = scenario_samples(av2_root, data_config, model_config)
    if scenarios:
        scenario_gt = np.stack([s.future for s in scenarios])
        results["scenarios"] = {"cv": score(*constant_velocity(scenarios, model_config.num_modes, data_config.dt),
                                            scenario_gt, seed)}
    for number, (source, samples) in enumerate((("none", without_map), ("gt", with_map)), 1):
        _stage(progress, f"[real-data] training forecaster {number} of 2: {FORECASTERS[source]} "
                         f"({train_config.epochs} epochs on {len(samples['train'])} samples)")
        run_dir = out_dir / f"real-forecast-{source}"   # not the benchmark's forecast-<source>, which it would replace
        train(samples["train"], samples["val"], model_config, train_config, data_config, run_dir, source,
              seed=seed, progress=progress)
        model = load_forecaster(run_dir / "model.pt")
        results[source] = score(*model.predict_samples(samples["test"]), gt, seed)
        if scenarios:
            held_out = scenarios if source == "gt" else [dataclasses.replace(s, ego_map=None) for s in scenarios]
            results["scenarios"][source] = score(*model.predict_samples(held_out), scenario_gt, seed)
    split_info = {"horizon_s": horizon_s, "scenarios": sorted({s.frame_id.split("/")[0] for s in scenarios}),
                  "split": {split: sorted({f.frame_id.split("/")[0] for f in fs}) for split, fs in frames.items()},
                  "samples": {split: len(s) for split, s in with_map.items()},
                  "test_agent_types": _counts(test),
                  "test_stationary_fraction": float(np.mean(np.hypot(*gt[:, -1].T) < STATIONARY_M))}
    return results, split_info


def scenario_samples(root: Path, data_config: ForecastDataConfig,
                     model_config: ForecastModelConfig) -> list[ForecastSample]:
    """Samples of every motion-forecasting scenario under ``root`` (none if it holds none), cut
    with the GT map at each scenario's forecast time. All of them are held out, whatever folder
    they are in: the models here train on the sensor logs only."""
    try:
        scenarios = find_scenarios(root)
    except ValueError:
        return []
    splits = scenario_splits(root, history_s=(data_config.history_steps - 1) * data_config.dt,
                             horizon_s=data_config.future_steps * data_config.dt, scenarios=scenarios)
    return extract_samples([f for frames in splits.values() for f in frames], forecaster_source(model_config, "gt"),
                           data_config)


def _counts(samples: list[ForecastSample]) -> dict[str, int]:
    types = [s.agent_type for s in samples]
    return {t: types.count(t) for t in sorted(set(types))}


def real_map_quality(checkpoint: Path, logs: list[Path], figure_dir: Path) -> dict:
    """Predict every sweep's map with a VectorMapNet checkpoint and score it against the converted map."""
    from vmn.model import load_model, predict_frames

    model = load_model(checkpoint)
    config = model.config
    frames = [f for log in logs for f in log_frames(log, window=Window(*config.window), classes=config.classes)]
    with_images = all(f.cameras for f in frames)
    if config.modality == "camera" and not with_images:
        return {"checkpoint": str(checkpoint), "modality": "camera",
                "skipped": "camera-only model and some sweeps have no camera images"}
    if config.modality == "fusion" and not with_images:
        frames = [dataclasses.replace(f, cameras=[_blank_camera()]) for f in frames]
        model.without_cameras()
    predictions = predict_frames(model, frames)
    gts = [f.gt_map for f in frames]
    bev_maps(frames, predictions, figure_dir)
    result = {"checkpoint": str(checkpoint), "modality": config.modality, "frames": len(frames),
              "camera_images": with_images,
              "predicted_elements": sum(len(m.elements) for m in predictions),
              "gt_elements": {c: sum(len(m.of_class(c)) for m in gts) for c in config.classes}}
    for metric in ("chamfer", "frechet"):
        result[metric] = map_ap(predictions, gts, metric=metric)
    return result


def _blank_camera() -> Camera:
    """A placeholder image so the fusion encoder builds its batch; ``without_cameras`` ignores it."""
    return Camera("ABSENT", np.zeros((2, 2, 3), np.uint8), np.eye(3), np.eye(4))


def render_real_data(metrics: dict) -> str:
    """The markdown section of ``real_data_report``."""
    data = metrics["data"]
    lidar = data["lidar"]
    lines = ["## Real data: Argoverse 2", "",
             f"Logs under `{data['root']}` (Argoverse 2, CC BY-NC-SA 4.0: non-commercial use, with attribution): "
             + ", ".join(f"`{name}` (LiDAR sweeps: {data['sweeps'][name]})" for name in data["logs"]) + ".", ""]
    lines += ["### LiDAR with the converted map", ""]
    lines += [f"![{Path(p).stem}]({p})" for p in metrics["figures"]] + [""]
    lines += _forecast_lines(metrics)
    lines += _map_lines(metrics["map"], lidar)
    return "\n".join(lines).rstrip() + "\n"


def _forecast_lines(metrics: dict) -> list[str]:
    data, schedule = metrics["data"], metrics["forecast_schedule"]
    split, samples = data["split"], data["samples"]
    lines = ["### Forecasting on the real tracks", "",
             f"Tracks of the annotated objects (`annotations.feather`, 10 Hz) in the city frame; one sample per "
             f"agent in the window at each annotation frame. Train: {', '.join(f'`{s}`' for s in split['train'])} "
             f"({samples['train']} samples; val: its last part, {samples['val']} samples, no target shared with "
             f"train); test: {', '.join(f'`{s}`' for s in split['test'])} ({samples['test']} samples: "
             + ", ".join(f"{n} {t}" for t, n in data["test_agent_types"].items()) + "). "
             f"Schedule: {schedule['epochs']} epochs, batch {schedule['batch_size']}, lr {schedule['lr']}, "
             f"{schedule['num_threads']} thread(s). minADE / minFDE in metres (K = 6), MR % at 2 m; "
             "brackets: bootstrap 95% interval.", "",
             ] + _forecast_table(metrics["forecasting"])
    lines += ["", f"{100 * data['test_stationary_fraction']:.0f}% of the test agents move less than "
              f"{STATIONARY_M:g} m in the {data['horizon_s']:g} s horizon (parked cars, standing "
              "pedestrians), which makes constant velocity hard to beat here; one short train log is far too "
              "little data for the learned models, so read this table as a check that the real-data path runs "
              "end to end, not as a measure of what a map is worth.", ""]
    scenarios = metrics["forecasting"].get("scenarios")
    if scenarios:
        lines += ["#### The same models on motion-forecasting scenarios", "",
                  f"{len(data['scenarios'])} scenario(s) under the root "
                  f"({', '.join(f'`{s}`' for s in data['scenarios'])}), cut at the official forecast time "
                  f"(step 49) in a window centred on the focal track, with the scenario's own map: "
                  f"{scenarios['gt']['samples']} sample(s), none of them seen in training (the models above "
                  "trained on the sensor logs only).", ""] + _forecast_table(scenarios) + [""]
    return lines


def _forecast_table(results: dict) -> list[str]:
    lines = ["| model | minADE | minFDE | MR % |", "|---|---|---|---|"]
    names = {"cv": "constant velocity", "none": "trajectories only", "gt": "+ real ground-truth map"}
    for key in ("cv", "none", "gt"):
        m = results[key]
        cells = []
        for column in FORECAST_COLUMNS:
            scale, digits = (100.0, 1) if column == "MR" else (1.0, 3)
            lo, hi = m["ci95"][column]
            cells.append(f"{scale * m[column]:.{digits}f} [{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]")
        lines.append(f"| {names[key]} | " + " | ".join(cells) + " |")
    return lines


def _map_lines(result: dict | None, lidar: dict) -> list[str]:
    lines = ["### VectorMapNet on the real sweeps", ""]
    if result is None:
        return lines + ["Not run: no map checkpoint was given (`--map-checkpoint`).", ""]
    if "skipped" in result:
        return lines + [f"Not run: {result['skipped']}.", ""]
    labels = list(result["chamfer"]["per_class"])
    lines += [f"Checkpoint `{result['checkpoint']}` ({result['modality']}), {result['frames']} sweeps, "
              f"{result['predicted_elements']} predicted elements; ground truth: "
              + ", ".join(f"{n} {c}" for c, n in result["gt_elements"].items()) + ". AP in %:", "",
              "| metric | " + " | ".join(labels) + " | mAP |", "|---|" + "---|" * (len(labels) + 1)]
    for metric in ("chamfer", "frechet"):
        r = result[metric]
        lines.append(f"| {metric} | " + " | ".join(f"{100 * r['per_class'][c]['AP']:.1f}" for c in labels)
                     + f" | {100 * r['mAP']:.1f} |")
    lines += ["", "![bev-pred-vs-gt](figures/real/bev-pred-vs-gt.png)", "",
              "**Domain gap, plainly.** The model was trained only on the synthetic world and has never seen a "
              f"real sweep. These sweeps have about {lidar['points_per_sweep']:,} returns "
              f"({lidar['points_in_window_per_sweep']:,} in the window; the synthetic LiDAR has 32 beams x 720 "
              f"azimuths), the ground lies near z = {lidar['ground_z_p5']:.2f} m (5th percentile of z in the "
              "window; synthetic ground is at z = 0), intensities are low (median "
              f"{lidar['intensity_p50']:.2f}, 99th percentile {lidar['intensity_p99']:.2f}, where synthetic "
              "paint is ~0.85 and asphalt ~0.08), and the streets are real (buildings, vegetation, uneven "
              "ground) where the synthetic world is a flat plane with box-shaped clutter."]
    if result["modality"] == "fusion" and not result.get("camera_images"):
        lines.append("The sample has no camera images: the fusion model ran with zero camera BEV features "
                     "(`VectorMapNet.without_cameras`), an input it was never trained on.")
    lines += ["Whatever these APs are, they measure that gap, not VectorMapNet on Argoverse 2.", ""]
    return lines


def _stage(progress: bool, text: str) -> None:
    """A stage's header: the training it announces prints unlabeled "epoch N" lines."""
    if progress:
        print(text, flush=True)
