"""Argoverse 2 adapters: sensor frames and agent tracks.

Reads a sensor log folder (``city_SE3_egovehicle.feather``, ``sensors/lidar/*.feather``,
``annotations.feather``, ``map/log_map_archive_*.json``) or a motion-forecasting
scenario folder (``scenario_*.parquet`` + ``log_map_archive_*.json``). Only pandas,
pyarrow and json are needed. The map archive's conversion into vector maps (its readers, the
divider rule) is in ``vmn/datasets/av2_map.py``.

The forecasting splits of sensor logs and of motion-forecasting scenarios are in
``forecasting/datasets/av2.py``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vmn.datasets.av2_map import find_map_archive, load_city_map, map_at_pose
from vmn.geometry import quaternion_matrices, quaternion_yaw
from vmn.types import DEFAULT_WINDOW, MAP_CLASSES, AgentTrack, Camera, Frame, Window

#: Annotation categories that move, and the suite's agent types for them.
AGENT_TYPES = {
    "REGULAR_VEHICLE": "car", "LARGE_VEHICLE": "truck", "BOX_TRUCK": "truck", "TRUCK": "truck",
    "TRUCK_CAB": "truck", "VEHICULAR_TRAILER": "truck", "BUS": "bus", "SCHOOL_BUS": "bus",
    "ARTICULATED_BUS": "bus", "MOTORCYCLE": "cyclist", "BICYCLE": "cyclist", "MOTORCYCLIST": "cyclist",
    "BICYCLIST": "cyclist", "WHEELED_RIDER": "cyclist", "PEDESTRIAN": "pedestrian",
    "WHEELCHAIR": "pedestrian", "STROLLER": "pedestrian",
}


def read_poses(log_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps_ns [T] int64, city_from_ego [T, 4, 4]) from ``city_SE3_egovehicle.feather``."""
    table = read_feather(Path(log_dir) / "city_SE3_egovehicle.feather")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = quaternion_matrices(table[["qw", "qx", "qy", "qz"]].to_numpy())
    poses[:, :3, 3] = table[["tx_m", "ty_m", "tz_m"]].to_numpy()
    order = np.argsort(table["timestamp_ns"].to_numpy())
    return table["timestamp_ns"].to_numpy()[order], poses[order]


def pose_at(timestamps_ns: np.ndarray, poses: np.ndarray, t_ns: int) -> np.ndarray:
    """The pose recorded nearest to ``t_ns`` (poses are logged far faster than sweeps)."""
    index = int(np.clip(np.searchsorted(timestamps_ns, t_ns), 1, len(timestamps_ns) - 1))
    if abs(timestamps_ns[index - 1] - t_ns) <= abs(timestamps_ns[index] - t_ns):
        index -= 1
    return poses[index]


def read_lidar(path: str | Path) -> np.ndarray:
    """[N, 4] float32 x, y, z, intensity in the ego frame (intensity scaled to [0, 1])."""
    table = read_feather(Path(path))
    points = table[["x", "y", "z", "intensity"]].to_numpy(dtype=np.float32)
    points[:, 3] /= 255.0
    return points


# Argoverse 2's ring cameras run at 20 Hz and its LiDAR at 10 Hz: an image this close to a sweep
# (half a LiDAR period) belongs to it.
CAMERA_SYNC_NS = 50_000_000


def camera_rig(log_dir: str | Path) -> dict[str, tuple[Path, np.ndarray, np.ndarray, np.ndarray]]:
    """``{camera name: (image folder, image timestamps ns [M] sorted, intrinsics [3, 3], ego <- camera
    [4, 4])}`` for every ``sensors/cameras/<name>/`` folder that holds ``<timestamp ns>.jpg`` images;
    empty when the log has none (the sample's logs have none).

    Calibration comes from ``calibration/intrinsics.feather`` (pinhole part: the radial
    distortion terms k1-k3 are not applied) and ``calibration/egovehicle_SE3_sensor.feather``,
    whose camera axes (x right, y down, z forward) are the suite's.
    """
    log_dir = Path(log_dir)
    cameras_dir = log_dir / "sensors" / "cameras"
    folders = sorted(d for d in cameras_dir.iterdir() if d.is_dir() and any(d.glob("*.jpg"))) \
        if cameras_dir.is_dir() else []
    if not folders:
        return {}
    intrinsics = read_feather(log_dir / "calibration" / "intrinsics.feather").set_index("sensor_name")
    extrinsics = read_feather(log_dir / "calibration" / "egovehicle_SE3_sensor.feather").set_index("sensor_name")
    rig = {}
    for folder in folders:
        if folder.name not in intrinsics.index or folder.name not in extrinsics.index:
            raise ValueError(f"{log_dir}: camera {folder.name!r} has images but no calibration in calibration/")
        k, e = intrinsics.loc[folder.name], extrinsics.loc[folder.name]
        matrix = np.array([[k.fx_px, 0.0, k.cx_px], [0.0, k.fy_px, k.cy_px], [0.0, 0.0, 1.0]])
        ego_from_camera = np.eye(4)
        ego_from_camera[:3, :3] = quaternion_matrices(np.array([[e.qw, e.qx, e.qy, e.qz]], dtype=np.float64))[0]
        ego_from_camera[:3, 3] = e.tx_m, e.ty_m, e.tz_m
        stamps = np.array(sorted(int(p.stem) for p in folder.glob("*.jpg")), dtype=np.int64)
        rig[folder.name] = (folder, stamps, matrix, ego_from_camera)
    return rig


def cameras_at(rig: dict, t_ns: int) -> list[Camera]:
    """The image of each camera of ``rig`` (``camera_rig``) taken within ``CAMERA_SYNC_NS`` of ``t_ns``."""
    from PIL import Image

    cameras = []
    for name, (folder, stamps, matrix, ego_from_camera) in rig.items():
        nearest = int(stamps[np.argmin(np.abs(stamps - t_ns))])
        if abs(nearest - t_ns) > CAMERA_SYNC_NS:
            continue
        with Image.open(folder / f"{nearest}.jpg") as image:
            pixels = np.asarray(image.convert("RGB"))
        cameras.append(Camera(name, pixels, matrix, ego_from_camera))
    return cameras


def log_frames(log_dir: str | Path, window: Window = DEFAULT_WINDOW, classes=MAP_CLASSES,
               reader: str = "plain") -> list[Frame]:
    """One ``Frame`` per LiDAR sweep of a sensor log, frame id ``<log id>/<timestamp ns>``, with the
    camera images taken with the sweep when the log has them (``camera_rig``)."""
    log_dir = Path(log_dir)
    sweeps = sorted((log_dir / "sensors" / "lidar").glob("*.feather"))
    if not sweeps:
        raise FileNotFoundError(f"{log_dir}: no LiDAR sweeps in sensors/lidar/")
    city_map = load_city_map(find_map_archive(log_dir), reader)
    timestamps, poses = read_poses(log_dir)
    tracks = annotation_tracks(log_dir) if (log_dir / "annotations.feather").exists() else []
    rig = camera_rig(log_dir)
    frames = []
    for sweep in sweeps:
        t_ns = int(sweep.stem)
        pose = pose_at(timestamps, poses, t_ns)
        frame_id = f"{log_dir.name}/{t_ns}"
        frames.append(Frame(frame_id, t_ns * 1e-9, cameras_at(rig, t_ns), read_lidar(sweep), pose,
                            map_at_pose(city_map, pose, frame_id, window, classes), tracks))
    return frames


def find_logs(root: str | Path) -> list[Path]:
    """Sensor-log folders at or below ``root`` (any depth, symlinks followed), sorted by log id.

    A log folder holds ``annotations.feather`` and ``city_SE3_egovehicle.feather``;
    ``root`` itself may be one.
    """
    logs = {folder for folder, files in walk_folders(root)
            if "annotations.feather" in files and "city_SE3_egovehicle.feather" in files}
    ids = [log.name for log in logs]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise ValueError(f"{root}: log {repeated[0]} appears in more than one folder")
    return sorted(logs, key=lambda log: log.name)


def annotation_tracks(log_dir: str | Path) -> list[AgentTrack]:
    """Tracks of moving objects from ``annotations.feather`` in the city frame, plus the ego.

    Every track shares the log's annotation timestamps; ``valid`` marks where it was
    annotated. Speed is the finite difference of consecutive annotated positions.
    """
    log_dir = Path(log_dir)
    table = read_feather(log_dir / "annotations.feather")
    pose_times, poses = read_poses(log_dir)
    times = np.unique(table["timestamp_ns"].to_numpy())
    frame_poses = np.stack([pose_at(pose_times, poses, t) for t in times])
    seconds = times * 1e-9
    step_of = {t: i for i, t in enumerate(times)}
    tracks = []
    for uuid, rows in table[table["category"].isin(list(AGENT_TYPES))].groupby("track_uuid", sort=True):
        steps = np.array([step_of[t] for t in rows["timestamp_ns"].to_numpy()])
        local = np.c_[rows[["tx_m", "ty_m", "tz_m"]].to_numpy(), np.ones(len(rows))]
        world = np.einsum("nij,nj->ni", frame_poses[steps], local)[:, :2]
        local_yaw = quaternion_yaw(rows[["qw", "qx", "qy", "qz"]].to_numpy())
        ego_yaw = np.arctan2(frame_poses[steps, 1, 0], frame_poses[steps, 0, 0])
        tracks.append(agent_track(str(uuid), AGENT_TYPES[rows["category"].iloc[0]], seconds, steps, world,
                             local_yaw + ego_yaw, rows["length_m"].iloc[0], rows["width_m"].iloc[0]))
    ego_yaw = np.arctan2(frame_poses[:, 1, 0], frame_poses[:, 0, 0])
    tracks.append(agent_track("ego", "ego", seconds, np.arange(len(times)), frame_poses[:, :2, 3], ego_yaw,
                         *default_size("ego")))
    return tracks


def walk_folders(root: str | Path):
    """``(folder, file names)`` of ``root`` and every folder below it, symbolic links followed."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder")
    for folder, subfolders, files in os.walk(root, followlinks=True):
        here = Path(folder).resolve()
        # Datasets are often linked in; only a link to a folder above this one would loop forever.
        subfolders[:] = [d for d in subfolders if not here.is_relative_to(Path(folder, d).resolve())]
        yield Path(folder), set(files)


def agent_track(track_id, agent_type, seconds, steps, xy, heading, length, width, speed=None):
    seconds = np.asarray(seconds, dtype=np.float64)
    n = len(seconds)
    x, y, yaw, spd = (np.full(n, np.nan) for _ in range(4))
    x[steps], y[steps], yaw[steps] = xy[:, 0], xy[:, 1], np.angle(np.exp(1j * heading))
    valid = np.zeros(n, dtype=bool)
    valid[steps] = True
    if speed is None:
        speed = np.zeros(len(steps))
        if len(steps) > 1:
            moved = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1])) / np.diff(seconds[steps])
            speed = np.r_[moved[0], moved]
    spd[steps] = speed
    return AgentTrack(track_id, agent_type, seconds, np.nan_to_num(x), np.nan_to_num(y), np.nan_to_num(yaw),
                      np.nan_to_num(spd), float(length), float(width), valid)


def default_size(agent_type: str) -> tuple[float, float]:
    return {"car": (4.5, 1.9), "ego": (4.9, 2.0), "bus": (12.0, 2.6), "pedestrian": (0.6, 0.6),
            "cyclist": (1.8, 0.7)}.get(agent_type, (4.5, 1.9))


def read_feather(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        import pandas as pd
    except ImportError as err:
        raise ImportError("reading Argoverse 2 files needs pandas and pyarrow: pip install 'vmnbench[av2]'") from err
    return pd.read_feather(path)
