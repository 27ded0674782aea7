"""Forecasting splits of Argoverse 2: sensor logs and motion-forecasting scenarios.

Forecasting on sensor logs (``annotation_frames``, ``forecast_splits``): one
sensorless ``Frame`` per annotation timestamp (10 Hz), frame id ``<log id>/<timestamp
ns>``, carrying the log's tracks and its converted map at the ego pose, so that
``forecasting.samples.extract_samples`` cuts history/future windows from it as from
synthetic frames. The split rule for a folder of logs is in ``forecast_splits``.

Forecasting on motion-forecasting scenarios (``scenario_frames``, ``find_scenarios``,
``scenario_splits``): one sensorless ``Frame`` per scenario, at its last observed step
(49), seen from the focal track; the split of a scenario follows the folder layout
(rule in ``scenario_splits``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vmn.datasets.av2 import (
    agent_track,
    annotation_tracks,
    default_size,
    find_logs,
    pose_at,
    read_feather,
    read_poses,
    walk_folders,
)
from vmn.datasets.av2_map import find_map_archive, load_city_map, map_at_pose
from vmn.types import DEFAULT_WINDOW, LABELS, MAP_CLASSES, AgentTrack, Frame, Window

#: Steps of an Argoverse 2 scenario: 5 s observed, then 6 s of future, at 10 Hz.
SCENARIO_OBSERVED_STEPS, SCENARIO_FUTURE_STEPS, SCENARIO_DT = 50, 60, 0.1
SCENARIO_SPLITS = ("train", "val", "test")
SCENARIO_TYPES = {"vehicle": "car", "bus": "bus", "pedestrian": "pedestrian", "cyclist": "cyclist",
                  "motorcyclist": "cyclist", "riderless_bicycle": "cyclist"}


def annotation_frames(log_dir: str | Path, window: Window = DEFAULT_WINDOW, classes=LABELS,
                      reader: str = "plain") -> list[Frame]:
    """One sensorless ``Frame`` per annotation timestamp of a sensor log, for forecasting.

    Frame ids are ``<log id>/<timestamp ns>``; a frame's agents are the whole tracks
    (``annotation_tracks``) of the objects annotated at its timestamp, plus the ego,
    and its map is the log's map in its ego frame, centrelines included by default
    (as in the synthetic ground truth the forecaster trains on).
    """
    log_dir = Path(log_dir)
    city_map = load_city_map(find_map_archive(log_dir), reader)
    pose_times, poses = read_poses(log_dir)
    tracks = annotation_tracks(log_dir)
    frames = []
    for step, t_ns in enumerate(np.unique(read_feather(log_dir / "annotations.feather")["timestamp_ns"])):
        pose = pose_at(pose_times, poses, t_ns)
        frame_id = f"{log_dir.name}/{t_ns}"
        # Only objects seen now can be forecast or be neighbours; leaving the others out
        # changes no sample and spares the sampler most of its work.
        present = [t for t in tracks if t.valid[step]]
        frames.append(Frame(frame_id, t_ns * 1e-9, [], np.zeros((0, 4), np.float32), pose,
                            map_at_pose(city_map, pose, frame_id, window, classes), present))
    return frames



def forecast_splits(root: str | Path, horizon_s: float = 3.0, val_fraction: float = 0.2,
                    window: Window = DEFAULT_WINDOW, classes=LABELS) -> dict[str, list[Frame]]:
    """Train / val / test frames (``annotation_frames``) of the sensor logs under ``root``.

    The rule, deterministic: logs sorted by id; the last log is the test split, the
    others train. Of each train log, the frames in the last ``val_fraction`` of the
    time that has a full future (``horizon_s`` seconds) after it are val, and only
    frames whose future ends before that part begins are train, so no val target
    is a train target.
    With the sample's two logs: train and val from 7fab2350, test on adcf7d18.
    """
    logs = find_logs(root)
    if len(logs) < 2:
        raise ValueError(f"{root}: forecasting needs at least two Argoverse 2 sensor logs (annotations.feather "
                         f"+ city_SE3_egovehicle.feather), found {len(logs)}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction: expected a value in (0, 1), got {val_fraction}")
    splits = {"train": [], "val": [], "test": annotation_frames(logs[-1], window, classes)}
    for log in logs[:-1]:
        frames = annotation_frames(log, window, classes)
        # Frames later than last_start have no full future; val takes the last part of the rest.
        start, last_start = frames[0].timestamp, frames[-1].timestamp - horizon_s
        val_start = last_start - val_fraction * (last_start - start)
        splits["val"] += [f for f in frames if f.timestamp >= val_start]
        splits["train"] += [f for f in frames if f.timestamp + horizon_s < val_start]
    return splits



def scenario_tracks(scenario_dir: str | Path) -> tuple[list[AgentTrack], str]:
    """Tracks of a motion-forecasting scenario (city frame, 10 Hz) and its focal track id.

    The autonomous vehicle (track ``AV``) becomes the suite's ``ego`` track; static
    and unknown objects are left out.
    """
    files = sorted(Path(scenario_dir).glob("scenario_*.parquet"))
    if not files:
        raise FileNotFoundError(f"{scenario_dir}: no scenario_*.parquet")
    import pandas as pd

    table = pd.read_parquet(files[0])
    num_steps = int(table["num_timestamps"].iloc[0])
    times = table["start_timestamp"].iloc[0] * 1e-9 + 0.1 * np.arange(num_steps)
    tracks = []
    for track_id, rows in table.groupby("track_id", sort=True):
        agent_type = "ego" if track_id == "AV" else SCENARIO_TYPES.get(rows["object_type"].iloc[0])
        if agent_type is None:
            continue
        steps = rows["timestep"].to_numpy()
        speed = np.hypot(rows["velocity_x"].to_numpy(), rows["velocity_y"].to_numpy())
        tracks.append(agent_track("ego" if track_id == "AV" else str(track_id), agent_type, times, steps,
                             rows[["position_x", "position_y"]].to_numpy(), rows["heading"].to_numpy(),
                             *default_size(agent_type), speed=speed))
    return tracks, str(table["focal_track_id"].iloc[0])



def scenario_frames(scenario_dir: str | Path, keyframe_steps=(SCENARIO_OBSERVED_STEPS - 1,),
                    window: Window = DEFAULT_WINDOW, classes=MAP_CLASSES, viewpoint: str = "focal") -> list[Frame]:
    """Sensorless ``Frame``s of a forecasting scenario at the given time steps, for forecasting.

    A frame's ``ego_pose`` is the viewpoint its map window is centred on, at the keyframe:
    ``viewpoint="focal"`` the focal track's pose, ``"av"`` the autonomous vehicle's. The
    focal view is the default because the official protocol scores the focal track,
    and the AV is often too far from it for a 60 x 30 m window (102 m in the sample
    scenario); the AV view is what an online mapper on the AV would see. Either way
    the AV stays the ``ego`` track, a neighbour that is never a forecast target.
    The ground-truth map comes from the scenario's map archive. Step 49 is the last
    observed step of an Argoverse 2 scenario. Frame ids: ``<scenario id>/<step, 6 digits>``.
    """
    if viewpoint not in ("focal", "av"):
        raise ValueError(f"viewpoint: expected 'focal' or 'av', got {viewpoint!r}")
    scenario_dir = Path(scenario_dir)
    tracks, focal = scenario_tracks(scenario_dir)
    centre_id = focal if viewpoint == "focal" else "ego"
    centre = next((t for t in tracks if t.track_id == centre_id), None)
    if centre is None:
        raise ValueError(f"{scenario_dir}: no track {centre_id!r} (the {viewpoint} viewpoint)")
    city_map = load_city_map(find_map_archive(scenario_dir))
    frames = []
    for step in keyframe_steps:
        if not centre.valid[step]:
            raise ValueError(f"{scenario_dir}: track {centre_id!r} (the {viewpoint} viewpoint) has no pose "
                             f"at step {step}")
        pose = np.eye(4)
        cos, sin = np.cos(centre.heading[step]), np.sin(centre.heading[step])
        pose[:2, :2] = [[cos, -sin], [sin, cos]]
        pose[:2, 3] = centre.x[step], centre.y[step]
        frame_id = f"{scenario_dir.name}/{step:06d}"
        frames.append(Frame(frame_id, float(centre.timestamps[step]), [], np.zeros((0, 4), np.float32), pose,
                            map_at_pose(city_map, pose, frame_id, window, classes), tracks))
    return frames



def find_scenarios(root: str | Path) -> list[Path]:
    """Scenario folders at or below ``root`` (any depth, symlinks followed), sorted by scenario id.

    A scenario folder holds ``scenario_*.parquet`` and ``log_map_archive_*.json``; its
    name is the scenario id, which must be unique under ``root``.
    """
    found = [folder for folder, files in walk_folders(root)
             if any(f.startswith("scenario_") and f.endswith(".parquet") for f in files)
             and any(f.startswith("log_map_archive_") and f.endswith(".json") for f in files)]
    if not found:
        raise ValueError(f"{root}: no Argoverse 2 forecasting scenarios (folders holding scenario_*.parquet "
                         f"and log_map_archive_*.json)")
    by_id: dict[str, list[Path]] = {}
    for folder in found:
        by_id.setdefault(folder.name, []).append(folder)
    repeated = sorted(i for i, folders in by_id.items() if len(folders) > 1)
    if repeated:
        where = ", ".join(str(f) for f in sorted(by_id[repeated[0]]))
        raise ValueError(f"{root}: scenario {repeated[0]} appears in more than one folder ({where})")
    return sorted(found, key=lambda folder: folder.name)



def scenario_splits(root: str | Path, history_s: float = 1.0, horizon_s: float = 3.0,
                    window: Window = DEFAULT_WINDOW, classes=LABELS,
                    viewpoint: str = "focal", scenarios: list[Path] | None = None) -> dict[str, list[Frame]]:
    """Train / val / test frames (``scenario_frames``) of the scenarios under ``root``
    (``scenarios``: what ``find_scenarios(root)`` already returned, to skip a second walk).

    The split rule: a scenario's split is the name of the nearest folder called
    ``train``, ``val`` or ``test`` between ``root`` (excluded) and the scenario folder,
    as in the official layout ``root/{train,val,test}/<scenario id>/``. A scenario under
    no such folder is ``test`` (evaluation only): pointing ``root`` at one split's
    folder, or at loose scenarios, gives test frames only. The official test split
    hides the future (its scenarios end at step 49), so it yields no scored samples;
    score on the val folder instead (e.g. ``root/val`` as a test root).

    Each scenario gives one frame, at step 49 (the last observed step), whatever the
    split. That is the official protocol's forecast time: histories end at the last
    observed step and futures cover the steps the official test split hides, so every
    scored sample is cut where the official benchmark forecasts from. Training also
    cuts samples a few steps earlier (``train_offsets_steps``). ``history_s`` (the
    current step excluded) and ``horizon_s`` are checked against the 4.9 s of history
    and 6 s of future that a scenario has around step 49. Centrelines are in the map
    by default, as for the sensor logs (``annotation_frames``).
    """
    has_history, has_future = (SCENARIO_OBSERVED_STEPS - 1) * SCENARIO_DT, SCENARIO_FUTURE_STEPS * SCENARIO_DT
    if history_s > has_history + 1e-9 or horizon_s > has_future + 1e-9:
        raise ValueError(f"Argoverse 2 scenarios have {has_history:.1f} s of history and {has_future:.1f} s of "
                         f"future around their last observed step; asked for {history_s:.1f} s and "
                         f"{horizon_s:.1f} s")
    splits = {name: [] for name in SCENARIO_SPLITS}
    for scenario in find_scenarios(root) if scenarios is None else scenarios:
        between = scenario.relative_to(root).parent.parts
        split = next((name for name in reversed(between) if name in SCENARIO_SPLITS), "test")
        splits[split] += scenario_frames(scenario, window=window, classes=classes, viewpoint=viewpoint)
    return splits
