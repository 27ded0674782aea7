"""Argoverse 2 adapters: vector maps, sensor frames and agent tracks.

Reads a sensor log folder (``city_SE3_egovehicle.feather``, ``sensors/lidar/*.feather``,
``annotations.feather``, ``map/log_map_archive_*.json``) or a motion-forecasting
scenario folder (``scenario_*.parquet`` + ``log_map_archive_*.json``). Only pandas,
pyarrow and json are needed; with ``reader="av2"`` the map archive is parsed by the
``av2`` package instead, and both readers give identical maps (tested).

Map conversion (after the rules MapTR and StreamMapNet use for Argoverse 2):
- ``ped_crossing``: edge1 followed by reversed edge2, closed;
- ``divider``: the painted lane-segment boundaries, connected into whole lines as
  StreamMapNet's and MapTR's Argoverse 2 extractors do (``_connect_dividers``):
  1. a boundary counts when its mark type is painted (not NONE or UNKNOWN);
  2. repeated pieces are dropped: a boundary shared by two neighbouring lane segments
     is stored by both (reversed when the lanes run in opposite directions) and is kept
     once (same points at centimetre resolution, in either order);
  3. pieces that lie on the drivable area's outline are dropped (those are road edges);
  4. a piece whose end lies within ``JOIN_TOLERANCE`` (0.1 m) of another's start is
     joined to it, and joined lines are joined again, so that a line painted along
     several lane segments becomes one divider. A boundary shared by lanes of opposite
     directions (kept once in step 2) has no direction of its own and may be joined
     by either end. At a fork or merge, where more than two piece ends meet, the pair
     that turns least is joined and the others start or end there. Pieces are not
     joined where the line would turn back by more than ``MAX_JOIN_TURN`` (90 degrees):
     those are two lines that touch at a point, as at a painted median's tip. A chain
     that comes back to its own start is closed. Mark types are not compared (a solid
     line that becomes dashed stays one divider). In the sample, joined ends coincide
     exactly, the nearest end-to-start gap that is not a junction is 0.28 m, and
     junctions turn by at most 34 degrees or by at least 129 (turning back).
     StreamMapNet joins any two ends within 0.1 m; MapTR merges lines where exactly
     two meet (shapely ``linemerge``); neither compares angles. The sample's three
     sweeps give 4 / 4 / 5 dividers (7 / 7 / 16 with each piece its own divider);
- ``boundary``: the outline (exterior and holes) of the union of drivable areas;
- ``centerline``: the midline of each lane segment.

Elements are moved into the ego frame with the ego's planar pose (x, y, yaw; roll
and pitch change BEV positions by millimetres at 30 m) and clipped to the window.

The forecasting splits of sensor logs and of motion-forecasting scenarios are in
``forecasting/datasets/av2.py``.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from vmn.geometry import (clip_polyline, quaternion_matrices, quaternion_yaw, resample_polyline,
                          world_to_ego_xy)
from vmn.types import DEFAULT_WINDOW, LABELS, MAP_CLASSES, AgentTrack, Camera, Frame, MapElement, VectorMap, Window

UNPAINTED = ("NONE", "UNKNOWN")
ROAD_EDGE_TOLERANCE = 0.5  # m: a painted line this close to the drivable outline is a road edge
JOIN_TOLERANCE = 0.1  # m: a divider piece ending this close to another's start continues into it
MAX_JOIN_TURN = np.pi / 2  # rad: divider pieces meeting at a sharper angle are two lines, not one
CENTERLINE_SAMPLES = 20
#: Annotation categories that move, and the suite's agent types for them.
AGENT_TYPES = {
    "REGULAR_VEHICLE": "car", "LARGE_VEHICLE": "truck", "BOX_TRUCK": "truck", "TRUCK": "truck",
    "TRUCK_CAB": "truck", "VEHICULAR_TRAILER": "truck", "BUS": "bus", "SCHOOL_BUS": "bus",
    "ARTICULATED_BUS": "bus", "MOTORCYCLE": "cyclist", "BICYCLE": "cyclist", "MOTORCYCLIST": "cyclist",
    "BICYCLIST": "cyclist", "WHEELED_RIDER": "cyclist", "PEDESTRIAN": "pedestrian",
    "WHEELCHAIR": "pedestrian", "STROLLER": "pedestrian",
}


@dataclass
class CityMap:
    """A log's map in the city frame: polylines as [N, 2] arrays, plus the drivable area."""

    ped_crossing: list[np.ndarray]
    divider: list[np.ndarray]
    boundary: list[np.ndarray]
    centerline: list[np.ndarray]
    drivable_area: shapely.Geometry

    def elements(self, label: str) -> list[np.ndarray]:
        return getattr(self, label)


def find_map_archive(folder: str | Path) -> Path:
    folder = Path(folder)
    found = sorted(folder.glob("log_map_archive_*.json")) + sorted(folder.glob("map/log_map_archive_*.json"))
    if not found:
        raise FileNotFoundError(f"{folder}: no log_map_archive_*.json (looked in the folder and in map/)")
    return found[0]


def load_city_map(archive: str | Path, reader: str = "plain") -> CityMap:
    """Parse a ``log_map_archive_*.json`` with the plain JSON reader or with ``av2``."""
    archive = Path(archive)
    if reader == "plain":
        raw = _read_archive_plain(archive)
    elif reader == "av2":
        raw = _read_archive_av2(archive)
    else:
        raise ValueError(f"reader: expected 'plain' or 'av2', got {reader!r}")
    return _build_city_map(*raw)


def _read_archive_plain(archive: Path):
    try:
        data = json.loads(archive.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{archive}: cannot read map archive ({err})") from None

    def xy(points):
        return np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)

    crossings = [(xy(c["edge1"]), xy(c["edge2"])) for c in data["pedestrian_crossings"].values()]
    lanes = [(xy(s["left_lane_boundary"]), s["left_lane_mark_type"], xy(s["right_lane_boundary"]),
              s["right_lane_mark_type"]) for s in data["lane_segments"].values()]
    areas = [xy(a["area_boundary"]) for a in data["drivable_areas"].values()]
    return crossings, lanes, areas


def _read_archive_av2(archive: Path):
    try:
        from av2.map.map_api import ArgoverseStaticMap
    except ImportError as err:
        raise ImportError("reader='av2' needs the av2 package: pip install 'vmnbench[av2]'") from err
    static_map = ArgoverseStaticMap.from_json(archive)
    crossings = [(c.edge1.xyz[:, :2], c.edge2.xyz[:, :2]) for c in static_map.vector_pedestrian_crossings.values()]
    lanes = [(s.left_lane_boundary.xyz[:, :2], s.left_mark_type.value, s.right_lane_boundary.xyz[:, :2],
              s.right_mark_type.value) for s in static_map.vector_lane_segments.values()]
    areas = [a.xyz[:, :2] for a in static_map.vector_drivable_areas.values()]
    return crossings, lanes, areas


def _build_city_map(crossings, lanes, areas) -> CityMap:
    ped_crossing = [np.vstack([edge1, edge2[::-1], edge1[:1]]) for edge1, edge2 in crossings]
    drivable = shapely.union_all([shapely.make_valid(Polygon(a)) for a in areas if len(a) >= 3])
    polygons = [g for g in getattr(drivable, "geoms", [drivable]) if g.geom_type == "Polygon"]
    boundary = [np.asarray(ring.coords) for p in polygons for ring in [p.exterior, *p.interiors]]
    outline = shapely.MultiLineString([shapely.LineString(b) for b in boundary]) if boundary else None
    pieces, two_way, seen = [], [], {}
    for left, left_mark, right, right_mark in lanes:
        for line, mark in ((left, left_mark), (right, right_mark)):
            if mark in UNPAINTED or len(line) < 2:
                continue
            key, forward = _geometry_key(line), _rounded(line)
            if key in seen:
                # A repeat; stored the other way round, the kept piece bounds lanes of both directions.
                kept, kept_forward = seen[key]
                if kept is not None and forward != kept_forward:
                    two_way[kept] = True
                continue
            if outline is not None and _lies_on(line, outline):
                seen[key] = (None, forward)
                continue
            seen[key] = (len(pieces), forward)
            pieces.append(line)
            two_way.append(False)
    divider = _connect_dividers(pieces, two_way)
    centerline = [_midline(left, right) for left, _, right, _ in lanes if len(left) >= 2 and len(right) >= 2]
    return CityMap(ped_crossing, divider, boundary, centerline, drivable)


def _rounded(line: np.ndarray) -> tuple:
    return tuple(map(tuple, np.round(line, 2)))


def _geometry_key(line: np.ndarray) -> tuple:
    """The same key for a polyline and its reverse, at centimetre resolution."""
    forward = _rounded(line)
    return min(forward, forward[::-1])


def _connect_dividers(pieces: list[np.ndarray], two_way: list[bool],
                      tolerance: float = JOIN_TOLERANCE) -> list[np.ndarray]:
    """Join divider pieces into whole lines (rule 4 of the module docstring).

    ``two_way[i]``: piece ``i`` may be joined by either end (a boundary between lanes of
    opposite directions); the others join only end to start. Every piece is used once; a
    joined line keeps one point where two pieces meet and runs the way its lowest-index
    one-way piece does (its lowest-index piece when all are two-way).
    """
    from scipy.spatial import cKDTree

    ends = [(i, side) for i in range(len(pieces)) for side in (0, 1)]  # side 0: start, 1: end
    if not ends:
        return []
    points = np.array([pieces[i][0] if side == 0 else pieces[i][-1] for i, side in ends])
    candidates = []
    for a, b in sorted(cKDTree(points).query_pairs(tolerance)):
        (i, side_i), (j, side_j) = ends[a], ends[b]
        if i != j and (side_i != side_j or two_way[i] or two_way[j]):
            turn = _turn(pieces[i], side_i, pieces[j], side_j)
            if turn <= MAX_JOIN_TURN:
                candidates.append((turn, a, b))
    link = {}  # (piece, side) -> the (piece, side) it is joined to
    for _, a, b in sorted(candidates):
        if ends[a] not in link and ends[b] not in link:
            link[ends[a]], link[ends[b]] = ends[b], ends[a]
    joined, used = [], set()
    # Open chains are walked from a free end; what is left after them are loops.
    walks = [end for end in ends if end not in link] + [(i, 0) for i in range(len(pieces))]
    for i, side in walks:
        if i in used:
            continue
        chain, closed = [], False   # chain: (piece index, walked forwards)
        while True:
            used.add(i)
            chain.append((i, side == 0))
            nxt = link.get((i, 1 - side))
            if nxt is None or nxt[0] in used:
                closed = nxt is not None
                break
            i, side = nxt
        parts = [pieces[k] if forwards else pieces[k][::-1] for k, forwards in chain]
        line = np.vstack([parts[0]] + [part[1:] for part in parts[1:]])
        if closed:
            line[-1] = line[0]
        one_way = [(k, forwards) for k, forwards in chain if not two_way[k]] or chain
        if not min(one_way)[1]:
            line = line[::-1].copy()
        joined.append(line)
    return joined


def _turn(first: np.ndarray, side_first: int, second: np.ndarray, side_second: int) -> float:
    """The angle (radians) a line turns by where it leaves ``first`` at its ``side_first``
    end (0 start, 1 end) and goes on into ``second`` from its ``side_second`` end."""
    into = first if side_first == 1 else first[::-1]
    out = second if side_second == 0 else second[::-1]
    a, b = _direction(into[::-1]), _direction(out)  # a: backwards from the junction
    return float(np.arccos(np.clip(-a @ b, -1.0, 1.0)))


def _direction(line: np.ndarray) -> np.ndarray:
    """Unit direction from a polyline's first point to its next distinct point."""
    steps = line[1:] - line[0]
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    far = np.flatnonzero(lengths > 1e-6)
    return steps[far[0]] / lengths[far[0]] if len(far) else np.zeros(2)


def _lies_on(line: np.ndarray, outline) -> bool:
    samples = shapely.points(resample_polyline(line, 10))
    return float(np.mean(shapely.distance(samples, outline))) < ROAD_EDGE_TOLERANCE


def _midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return 0.5 * (resample_polyline(left, CENTERLINE_SAMPLES) + resample_polyline(right, CENTERLINE_SAMPLES))


def map_at_pose(city_map: CityMap, city_from_ego: np.ndarray, frame_id: str, window: Window = DEFAULT_WINDOW,
                classes=MAP_CLASSES) -> VectorMap:
    """The ``VectorMap`` an ego at ``city_from_ego`` (4 x 4) sees inside ``window``."""
    unknown = [c for c in classes if c not in LABELS]
    if unknown:
        raise ValueError(f"classes: unknown label {unknown[0]!r}")
    reach = np.hypot(max(abs(window.xmin), abs(window.xmax)), max(abs(window.ymin), abs(window.ymax)))
    centre = city_from_ego[:2, 3]
    elements = []
    for label in classes:
        for line in city_map.elements(label):
            # Cheap rejection: a polyline whose box is out of reach cannot touch the window.
            gap = np.maximum(0.0, np.maximum(line.min(axis=0) - centre, centre - line.max(axis=0)))
            if np.hypot(*gap) > reach:
                continue
            local = world_to_ego_xy(line, city_from_ego)
            for piece in clip_polyline(local, window, closed_as_polygon=(label == "ped_crossing")):
                elements.append(MapElement(label, piece))
    return VectorMap(frame_id, elements, window)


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
