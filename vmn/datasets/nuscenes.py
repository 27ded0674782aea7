"""nuScenes adapters through ``nuscenes-devkit`` (an optional extra, imported lazily).

Map conversion follows HDMapNet's rules on the map expansion:
- ``ped_crossing``: the outline of each ``ped_crossing`` polygon, closed;
- ``divider``: the ``road_divider`` and ``lane_divider`` lines;
- ``boundary``: the outline (exterior and holes) of the union of the
  ``road_segment`` and ``lane`` polygons;
- ``centerline``: each lane's arcline path, discretized (when the map has it).

Frames: one per keyframe (sample) of a scene, frame id ``<scene name>/<sample index>``:
LIDAR_TOP moved into the ego frame, the six cameras when their images exist,
the ego pose of the LiDAR sweep. Agent tracks come from the annotations (2 Hz).

The forecasting splits of the annotated keyframes are in ``forecasting/datasets/nuscenes.py``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely

from vmn.geometry import clip_polyline, quaternion_matrices, quaternion_yaw, world_to_ego_xy
from vmn.types import DEFAULT_WINDOW, LABELS, MAP_CLASSES, AgentTrack, Camera, Frame, MapElement, VectorMap, Window

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
CENTERLINE_RESOLUTION = 1.0  # m between discretized centreline poses
AGENT_TYPES = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus",
               "vehicle.bus.bendy": "bus", "vehicle.construction": "truck", "vehicle.trailer": "truck",
               "vehicle.emergency.police": "car", "vehicle.emergency.ambulance": "truck",
               "vehicle.motorcycle": "cyclist", "vehicle.bicycle": "cyclist",
               "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
               "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian"}


def open_nuscenes(root: str | Path, version: str = "v1.0-trainval"):
    """A ``nuscenes.NuScenes`` database, with a clear error when the devkit or the tables are missing."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as err:
        raise ImportError("nuScenes support needs nuscenes-devkit: pip install 'vmnbench[nuscenes]'") from err
    root = Path(root)
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.glob("v1.0-*")) if root.is_dir() else []
        raise FileNotFoundError(f"{root}: no {version}/ tables folder (found: {', '.join(found) or 'none'})")
    return NuScenes(version=version, dataroot=str(root), verbose=False)


def load_map(root: str | Path, location: str):
    from nuscenes.map_expansion.map_api import NuScenesMap

    path = Path(root) / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no map expansion file for {location}")
    return NuScenesMap(dataroot=str(root), map_name=location)


class MapGeometry:
    """The polylines and surfaces of one map expansion, extracted once.

    The devkit's patch query keeps a line only when one of its nodes lies in the
    patch, which misses long, sparsely noded lines; boxes computed here do not.
    """

    def __init__(self, nusc_map):
        self.nusc_map = nusc_map
        self.ped_crossing = [np.asarray(nusc_map.extract_polygon(r["polygon_token"]).exterior.coords)
                             for r in nusc_map.ped_crossing]
        self.divider = [np.asarray(line.coords) for layer in ("road_divider", "lane_divider")
                        for line in (nusc_map.extract_line(r["line_token"]) for r in getattr(nusc_map, layer))
                        if line.length > 0]
        self.surfaces = np.array([shapely.make_valid(nusc_map.extract_polygon(r["polygon_token"]))
                                  for layer in ("road_segment", "lane") for r in getattr(nusc_map, layer)])
        self.surface_tree = shapely.STRtree(self.surfaces)
        self.lane_tokens = [r["token"] for r in nusc_map.lane]
        self.lane_tree = shapely.STRtree([nusc_map.extract_polygon(r["polygon_token"]) for r in nusc_map.lane])

    def polylines_near(self, label: str, patch) -> list[np.ndarray]:
        """The ``label`` polylines (world frame) that may touch the box ``patch`` (shapely)."""
        if label in ("ped_crossing", "divider"):
            return [p for p in getattr(self, label) if shapely.intersects(patch, shapely.box(*p.min(0), *p.max(0)))]
        if label == "boundary":
            union = shapely.union_all(self.surfaces[self.surface_tree.query(patch)])
            return [np.asarray(r.coords) for part in getattr(union, "geoms", [union])
                    if part.geom_type == "Polygon" for r in [part.exterior, *part.interiors]]
        tokens = [self.lane_tokens[i] for i in self.lane_tree.query(patch)]
        poses = self.nusc_map.discretize_lanes(tokens, CENTERLINE_RESOLUTION).values() if tokens else []
        return [np.asarray(p)[:, :2] for p in poses if len(p) >= 2]


def map_at_pose(geometry: MapGeometry, global_from_ego: np.ndarray, frame_id: str,
                window: Window = DEFAULT_WINDOW, classes=MAP_CLASSES) -> VectorMap:
    """The ``VectorMap`` an ego at ``global_from_ego`` (4 x 4) sees inside ``window``."""
    unknown = [c for c in classes if c not in LABELS]
    if unknown:
        raise ValueError(f"classes: unknown label {unknown[0]!r}")
    x, y = global_from_ego[:2, 3]
    reach = np.hypot(max(abs(window.xmin), abs(window.xmax)), max(abs(window.ymin), abs(window.ymax)))
    patch = shapely.box(x - reach, y - reach, x + reach, y + reach)
    elements = []
    for label in classes:
        for polyline in geometry.polylines_near(label, patch):
            local = world_to_ego_xy(polyline, global_from_ego)
            for piece in clip_polyline(local, window, closed_as_polygon=(label == "ped_crossing")):
                elements.append(MapElement(label, piece))
    return VectorMap(frame_id, elements, window)


def scene_frames(nusc, scene_name: str, window: Window = DEFAULT_WINDOW, classes=MAP_CLASSES,
                 sensors: bool = True, geometries: dict | None = None) -> list[Frame]:
    """The keyframes of one scene as ``Frame``s.

    ``geometries``: a cache of ``MapGeometry`` by location, filled as scenes need them, so
    that the scenes of one split read each map expansion once.
    """
    scenes = {s["name"]: s for s in nusc.scene}
    if scene_name not in scenes:
        raise ValueError(f"scene: no scene named {scene_name!r} (have {len(scenes)} scenes)")
    scene = scenes[scene_name]
    location = nusc.get("log", scene["log_token"])["location"]
    geometries = {} if geometries is None else geometries
    if location not in geometries:
        geometries[location] = MapGeometry(load_map(nusc.dataroot, location))
    geometry = geometries[location]
    tracks = scene_tracks(nusc, scene_name)
    frames, token, index = [], scene["first_sample_token"], 0
    while token:
        sample = nusc.get("sample", token)
        lidar_record = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ego_pose = _pose_matrix(nusc.get("ego_pose", lidar_record["ego_pose_token"]))
        frame_id = f"{scene_name}/{index:06d}"
        lidar = _lidar_in_ego(nusc, lidar_record) if sensors else np.zeros((0, 4), np.float32)
        cameras = _cameras(nusc, sample) if sensors else []
        frames.append(Frame(frame_id, sample["timestamp"] * 1e-6, cameras, lidar, ego_pose,
                            map_at_pose(geometry, ego_pose, frame_id, window, classes), tracks))
        token, index = sample["next"], index + 1
    return frames


def scene_tracks(nusc, scene_name: str) -> list[AgentTrack]:
    """Annotated agents of a scene (global frame, keyframe timestamps), plus the ego."""
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    samples, token = [], scene["first_sample_token"]
    while token:
        samples.append(nusc.get("sample", token))
        token = samples[-1]["next"]
    times = np.array([s["timestamp"] * 1e-6 for s in samples])
    states: dict[str, dict] = {}
    for step, sample in enumerate(samples):
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            agent_type = AGENT_TYPES.get(ann["category_name"])
            if agent_type is None:
                continue
            entry = states.setdefault(ann["instance_token"], {"type": agent_type, "size": ann["size"], "steps": {}})
            entry["steps"][step] = (*ann["translation"][:2], _record_yaw(ann))
    tracks = []
    for instance, entry in sorted(states.items()):
        tracks.append(_track(instance, entry["type"], times, entry["steps"], entry["size"][1], entry["size"][0]))
    ego_steps = {}
    for step, sample in enumerate(samples):
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        ego_steps[step] = (*pose["translation"][:2], _record_yaw(pose))
    tracks.append(_track("ego", "ego", times, ego_steps, 4.9, 2.0))
    return tracks


def _track(track_id: str, agent_type: str, times: np.ndarray, steps: dict, length: float, width: float):
    n = len(times)
    x, y, heading, speed = (np.zeros(n) for _ in range(4))
    valid = np.zeros(n, dtype=bool)
    for step, (px, py, yaw) in steps.items():
        x[step], y[step], heading[step], valid[step] = px, py, yaw, True
    observed = np.flatnonzero(valid)
    if len(observed) > 1:
        moved = np.hypot(np.diff(x[observed]), np.diff(y[observed])) / np.diff(times[observed])
        speed[observed] = np.r_[moved[0], moved]
    return AgentTrack(track_id, agent_type, times, x, y, heading, speed, float(length), float(width), valid)


def _lidar_in_ego(nusc, record) -> np.ndarray:
    path = Path(nusc.dataroot) / record["filename"]
    if not path.is_file():
        raise FileNotFoundError(f"{path}: LiDAR file missing")
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, :4].copy()
    sensor = _pose_matrix(nusc.get("calibrated_sensor", record["calibrated_sensor_token"]))
    points[:, :3] = points[:, :3] @ sensor[:3, :3].T + sensor[:3, 3]
    points[:, 3] /= 255.0
    return points


def _cameras(nusc, sample) -> list[Camera]:
    import matplotlib.image

    cameras = []
    for name in CAMERAS:
        if name not in sample["data"]:
            continue
        record = nusc.get("sample_data", sample["data"][name])
        path = Path(nusc.dataroot) / record["filename"]
        if not path.is_file():
            continue
        calibration = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
        image = np.asarray(matplotlib.image.imread(path))
        if image.dtype != np.uint8:
            image = (np.clip(image, 0, 1) * 255).astype(np.uint8)
        cameras.append(Camera(name, image[..., :3], np.asarray(calibration["camera_intrinsic"]),
                              _pose_matrix(calibration)))
    return cameras


def _pose_matrix(record: dict) -> np.ndarray:
    """4 x 4 transform from a record with ``translation`` and ``rotation`` (w, x, y, z)."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrices(np.asarray([record["rotation"]], dtype=np.float64))[0]
    matrix[:3, 3] = record["translation"]
    return matrix


def _record_yaw(record: dict) -> float:
    return float(quaternion_yaw([record["rotation"]])[0])


def split_frames(root: str | Path, split: str, sensors: bool = True, classes=MAP_CLASSES) -> list[Frame]:
    """The keyframes of every scene of ``split`` (a nuscenes-devkit split name, or ``all``)."""
    root = Path(root)
    versions = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
    if not versions:
        raise FileNotFoundError(f"{root}: no v1.0-* tables folder; is this a nuScenes root?")
    nusc = open_nuscenes(root, versions[0])
    names = [s["name"] for s in nusc.scene]
    if split != "all":
        from nuscenes.utils.splits import create_splits_scenes

        splits = create_splits_scenes()
        if split not in splits:
            raise ValueError(f"split: unknown nuScenes split {split!r}; expected all or one of {', '.join(splits)}")
        names = [n for n in names if n in set(splits[split])]
    geometries: dict = {}
    return [frame for name in names
            for frame in scene_frames(nusc, name, classes=classes, sensors=sensors, geometries=geometries)]
