"""One scene of a synthetic dataset, made from its seed: the arrays of its shard (``generate_scene``).

A scene's layout (drawn, or assigned to the scenes of a split of ``DataConfig.stratify_layouts``
by systematic sampling: ``assigned_layouts``), road and static map (``sim.roads``,
``sim.static_map``), traffic (``sim.traffic``), and at each keyframe the ego-frame ground-truth
map, the LiDAR sweep and the camera images (``sim.lidar``, ``sim.camera``, on the ``sim.raster``
ground model). The scene draws everything from its own seed, ``SeedSequence([seed, scene index])``,
so its arrays do not depend on what was generated before it; it computes in its caller's process,
with that process's SIMD dispatch (``sim/dispatch.py``). The format is documented in
``vmn/datasets/synthetic.py``; ``sim.dataset`` writes the shards and the manifest.
"""
from __future__ import annotations

import hashlib
import json
import time
import warnings
from typing import Sequence

import numpy as np

from sim.camera import CameraView, perturb, rig
from sim.config import DataConfig, SensorConfig
from sim.gt_map import MapExtractor
from sim.lidar import BOX_INTENSITY, scan
from sim.raster import GroundRaster, SceneGeometry, to_local_boxes
from sim.roads import build_road
from sim.static_map import build_static_map
from sim.traffic import simulate
from vmn.datasets.synthetic import FORMAT_VERSION, INTENSITY_SCALE, LIDAR_SCALE, SPLITS
from vmn.types import Window

VEHICLE_PALETTE = np.array([[200, 30, 30], [30, 60, 160], [220, 220, 220], [30, 30, 30], [140, 140, 150],
                            [200, 160, 30], [40, 120, 60], [120, 40, 120]], dtype=np.float64)
PEDESTRIAN_COLOUR = np.array([170, 80, 60.0])
CLUTTER_COLOUR = np.array([110, 105, 100.0])


def stratified_layouts(layouts: Sequence[str], weights: Sequence[float], count: int) -> list[str]:
    """``count`` layouts in proportion to ``weights``: scene j takes the layout whose share of the
    cumulative weights holds the quantile (j + 1/2) / count (systematic sampling)."""
    edges = np.cumsum(np.asarray(weights, dtype=np.float64))
    quantiles = (np.arange(count) + 0.5) / count * edges[-1]
    return [layouts[int(i)] for i in np.searchsorted(edges, quantiles, side="right")]


def assigned_layouts(cfg: DataConfig) -> dict[int, str]:
    """Scene index -> layout for the scenes of ``cfg.stratify_layouts``' splits (others draw theirs)."""
    assigned, start = {}, 0
    for split, count in zip(SPLITS, (cfg.train_scenes, cfg.val_scenes, cfg.test_scenes)):
        if split in cfg.stratify_layouts:
            for offset, layout in enumerate(stratified_layouts(cfg.layouts, cfg.layout_weights, count)):
                assigned[start + offset] = layout
        start += count
    return assigned


def generate_scene(index: int, seed: int, cfg: DataConfig, sensors: SensorConfig,
                   timings: dict | None = None) -> dict[str, np.ndarray]:
    """All arrays of one scene's shard. ``timings`` (if given) accumulates seconds per stage."""
    timings = timings if timings is not None else {}
    clock = _Clock(timings)
    streams = np.random.SeedSequence([seed, index]).spawn(3)
    world_rng, traffic_rng, sensor_rng = (np.random.default_rng(s) for s in streams)
    weights = np.asarray(cfg.layout_weights, dtype=np.float64)
    drawn = cfg.layouts[int(world_rng.choice(len(cfg.layouts), p=weights / weights.sum()))]
    # The draw is made either way, so a scene keeps its random stream whichever layout it takes.
    layout = assigned_layouts(cfg).get(index, drawn)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        road = build_road(layout, world_rng)
    static = build_static_map(road, world_rng, cfg.crossings_per_km, cfg.junction_crossing_prob,
                              cfg.clutter_per_100m)
    clock.lap("road")
    rec = simulate(road, static, traffic_rng, warmup_s=cfg.warmup_s, duration_s=cfg.duration_s, hz=cfg.track_hz,
                   substeps=cfg.sim_substeps, spacing=tuple(cfg.vehicle_spacing), truck_fraction=cfg.truck_fraction,
                   van_fraction=cfg.van_fraction, pedestrian_rate=cfg.pedestrians_per_crossing_min)
    clock.lap("simulation")

    hz = cfg.track_hz
    stride = max(int(round(hz / cfg.keyframe_hz)), 1)
    past, future = int(round(cfg.track_past_s * hz)), int(round(cfg.track_future_s * hz))
    steps = [k for k in range(past, len(rec.timestamps) - future, stride) if rec.valid[0, k]]
    window = Window(cfg.window_x[0], cfg.window_x[1], cfg.window_y[0], cfg.window_y[1])
    extractor = MapExtractor(static, window, cfg.simplify_tolerance)
    geometry = SceneGeometry(static)
    cameras = rig(sensors)
    scene_id = f"scene-{index:04d}"
    out: dict[str, np.ndarray] = {}
    poses, maps, frame_ids = [], [], []
    reported = [perturb(extrinsics, sensors, sensor_rng) for _, _, extrinsics in cameras]
    views = [CameraView(intrinsics, extrinsics, sensors, sensors.raster_extent)
             for _, intrinsics, extrinsics in cameras] if sensors.cameras else []
    colours = _agent_colours(rec)
    for k, step in enumerate(steps):
        pose = _pose(rec.x[0, step], rec.y[0, step], rec.heading[0, step])
        frame_id = f"{scene_id}/{k:06d}"
        maps.append(extractor.extract(pose, frame_id).to_dict())
        poses.append(pose)
        frame_ids.append(frame_id)
        clock.lap("map")
        if not (sensors.lidar or sensors.cameras):
            continue
        raster = GroundRaster(geometry, pose[:2, 3], sensors.raster_extent, sensors.raster_resolution)
        boxes, intensity, box_colours = _boxes(rec, step, static, pose, colours)
        clock.lap("lidar")
        if sensors.lidar:
            points = scan(raster, pose, boxes, intensity, sensors, sensor_rng)
            out[f"lidar_xyz_{k:03d}"] = np.round(points[:, :3] * LIDAR_SCALE).astype(np.int16)
            out[f"lidar_i_{k:03d}"] = np.round(points[:, 3] * INTENSITY_SCALE).astype(np.uint8)
            clock.lap("lidar")
        if sensors.cameras:
            out[f"images_{k:03d}"] = np.stack([view.render(raster, pose, boxes, box_colours, sensor_rng)
                                               for view in views])
            clock.lap("camera")

    meta = {
        "format_version": FORMAT_VERSION, "scene_id": scene_id, "scene_index": index, "seed": seed,
        "layout": layout, "camera_names": [name for name, _, _ in cameras],
        "keyframe_steps": steps, "frame_ids": frame_ids, "track_past_steps": past, "track_future_steps": future,
        "track_ids": rec.track_ids, "agent_types": rec.agent_types, "gt_maps": maps,
    }
    out["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    out["timestamps"] = rec.timestamps[steps].astype(np.float64)
    out["ego_pose"] = np.array(poses).reshape(-1, 4, 4)
    out["intrinsics"] = np.array([intrinsics for _, intrinsics, _ in cameras])
    out["extrinsics"] = np.array(reported)
    out["tracks_t"] = rec.timestamps
    for name in ("x", "y", "heading", "speed", "valid", "length", "width", "height", "crashed"):
        out[f"tracks_{name}"] = getattr(rec, name)
    out.update(static.to_arrays())
    return out


class _Clock:
    def __init__(self, timings: dict):
        self.timings, self.last = timings, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now


def _pose(x: float, y: float, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[0, 3], pose[1, 3] = x, y
    return pose


def _agent_colours(rec) -> np.ndarray:
    colours = []
    for track, kind in zip(rec.track_ids, rec.agent_types):
        if kind == "pedestrian":
            colours.append(PEDESTRIAN_COLOUR)
        else:
            digest = int(hashlib.sha256(track.encode()).hexdigest()[:8], 16)
            colours.append(VEHICLE_PALETTE[digest % len(VEHICLE_PALETTE)])
    return np.array(colours).reshape(-1, 3)


def _boxes(rec, step, static, pose, colours):
    """Boxes of the other agents and the clutter at ``step``, in the ego frame, with intensities and colours."""
    others = np.flatnonzero(rec.valid[:, step])
    others = others[others != 0]  # the ego's own body is not sensed
    agents = np.stack([rec.x[others, step], rec.y[others, step], np.zeros(len(others)), rec.heading[others, step],
                       rec.length[others], rec.width[others], rec.height[others]], axis=1)
    clutter = static.clutter
    clutter_boxes = np.stack([clutter[:, 0], clutter[:, 1], np.zeros(len(clutter)), clutter[:, 2],
                              clutter[:, 3], clutter[:, 4], clutter[:, 5]], axis=1) \
        if len(clutter) else np.zeros((0, 7))
    near = np.hypot(clutter_boxes[:, 0] - pose[0, 3], clutter_boxes[:, 1] - pose[1, 3]) < 80.0
    clutter_boxes = clutter_boxes[near]
    boxes = to_local_boxes(np.concatenate([agents, clutter_boxes]), pose)
    kinds = [rec.agent_types[a] for a in others]
    intensity = np.array([BOX_INTENSITY["pedestrian" if t == "pedestrian" else "vehicle"] for t in kinds]
                         + [BOX_INTENSITY["clutter"]] * len(clutter_boxes))
    box_colours = np.concatenate([colours[others], np.tile(CLUTTER_COLOUR, (len(clutter_boxes), 1))])
    return boxes, intensity, box_colours
