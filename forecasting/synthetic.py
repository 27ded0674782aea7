"""Synthetic curved-road scenes where the map matters, for tests and quick experiments.

Each scene is one three-lane road whose curvature changes piecewise at random
places; every vehicle keeps its lane at its own (slowly varying) speed. One second
of history shows the current curvature only, so a forecaster that sees the lane
dividers ahead can predict where a curve starts and a map-blind one cannot.

It is not the benchmark's data (that is ``sim/``'s highway-env scenes): it is small and
fast, and its map provably matters, which the forecasting tests and
``benchmarks/bench_forecast.py`` need. ``python -m forecasting.synthetic --out DIR`` writes
``DIR/{train,val,test}/frames.jsonl``.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from forecasting.frames_io import write_frames
from forecasting.transforms import apply, invert, se2
from vmn.geometry import clip_polyline, simplify_rdp
from vmn.types import DEFAULT_WINDOW, AgentTrack, Frame, MapElement, VectorMap


@dataclass
class SceneConfig:
    duration: float = 20.0               # seconds of track per scene
    dt: float = 0.1
    frame_every: float = 1.0             # seconds between frames
    history: float = 1.0                 # track kept before / after a frame's time
    future: float = 3.0
    lane_width: float = 3.5
    num_lanes: int = 3
    segment_length: tuple[float, float] = (15.0, 40.0)   # metres of constant curvature
    max_curvature: float = 0.03          # 1/m
    speed: tuple[float, float] = (6.0, 13.0)             # m/s
    num_vehicles: int = 6
    spawn_ahead: tuple[float, float] = (-25.0, 30.0)     # metres from the ego along the road
    position_noise: float = 0.03         # m, observation noise


def road_centre(rng: np.random.Generator, length: float, config: SceneConfig, step: float = 0.5):
    """Dense centreline: points [N, 2], headings [N], normals [N, 2] at arc lengths [N]."""
    arc = np.arange(0.0, length, step)
    curvature = np.zeros_like(arc)
    start = 0.0
    while start < length:
        end = start + rng.uniform(*config.segment_length)
        kappa = 0.0 if rng.random() < 0.3 else rng.uniform(-config.max_curvature, config.max_curvature)
        curvature[(arc >= start) & (arc < end)] = kappa
        start = end
    heading = np.concatenate([[0.0], np.cumsum(curvature[:-1] * step)])
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    points = np.concatenate([[[0.0, 0.0]], np.cumsum(direction[:-1] * step, axis=0)])
    normals = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    return arc, points, heading, normals


def make_scene(scene_id: str, rng: np.random.Generator, config: SceneConfig | None = None) -> list[Frame]:
    config = SceneConfig() if config is None else config
    times = np.round(np.arange(0.0, config.duration + 1e-9, config.dt), 6)
    margin = config.speed[1] * config.duration + 2 * abs(config.spawn_ahead[0]) + 100.0
    arc, centre, heading, normals = road_centre(rng, margin + 100.0, config)
    lanes = (np.arange(config.num_lanes) - (config.num_lanes - 1) / 2) * config.lane_width

    ego_start = 60.0
    tracks = []
    for i in range(config.num_vehicles + 1):
        lane = lanes[config.num_lanes // 2] if i == 0 else rng.choice(lanes)
        s0 = ego_start if i == 0 else ego_start + rng.uniform(*config.spawn_ahead)
        v, wobble, phase = rng.uniform(*config.speed), rng.uniform(0.0, 1.0), rng.uniform(0, 2 * np.pi)
        s = s0 + v * times + wobble * np.sin(0.4 * times + phase)
        x = np.interp(s, arc, centre[:, 0] + lane * normals[:, 0])
        y = np.interp(s, arc, centre[:, 1] + lane * normals[:, 1])
        yaw = np.interp(s, arc, heading)
        x, y = (x + rng.normal(0, config.position_noise, x.shape), y + rng.normal(0, config.position_noise, y.shape))
        speed = np.gradient(s, times)
        track_id, kind = ("ego", "ego") if i == 0 else (f"veh-{i}", "car")
        tracks.append(AgentTrack(track_id, kind, times, x, y, yaw, speed, 4.5, 1.8, np.ones(len(times), bool)))

    edges = np.concatenate([lanes[:-1] + config.lane_width / 2, [lanes[0] - config.lane_width / 2,
                                                                 lanes[-1] + config.lane_width / 2]])
    labels = ["divider"] * (config.num_lanes - 1) + ["boundary", "boundary"]
    lines = [centre + offset * normals for offset in edges]

    frames = []
    ego = tracks[0]
    for index, now in enumerate(np.arange(config.history, config.duration - config.future + 1e-9,
                                          config.frame_every)):
        step = int(round(now / config.dt))
        world_from_ego = se2(ego.x[step], ego.y[step], ego.heading[step])
        ego_from_world = invert(world_from_ego)
        elements = []
        for label, line in zip(labels, lines):
            near = np.hypot(*(line - [ego.x[step], ego.y[step]]).T) < 80.0
            if near.sum() < 2:
                continue
            for piece in clip_polyline(apply(ego_from_world, line[near]), DEFAULT_WINDOW):
                piece = simplify_rdp(piece, 0.05)
                if len(piece) >= 2:
                    elements.append(MapElement(label, piece))
        frame_id = f"{scene_id}/{index:06d}"
        keep = (times >= now - config.history - 1e-6) & (times <= now + config.future + 1e-6)
        windowed = [AgentTrack(t.track_id, t.agent_type, t.timestamps[keep], t.x[keep], t.y[keep],
                               t.heading[keep], t.speed[keep], t.length, t.width, t.valid[keep]) for t in tracks]
        pose = np.eye(4)
        pose[:2, :2], pose[:2, 3] = world_from_ego[:2, :2], world_from_ego[:2, 2]
        frames.append(Frame(frame_id, float(now), [], np.zeros((0, 4), np.float32), pose,
                            VectorMap(frame_id, elements, DEFAULT_WINDOW), windowed))
    return frames


def make_frames(num_scenes: int, seed: int, prefix: str = "synth", config: SceneConfig | None = None) -> list[Frame]:
    config = SceneConfig() if config is None else config
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(num_scenes):
        frames.extend(make_scene(f"{prefix}-{i:04d}", rng, config))
    return frames


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="dataset folder to write")
    parser.add_argument("--scenes", type=int, nargs=3, default=[40, 8, 16], metavar=("TRAIN", "VAL", "TEST"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for offset, (split, count) in enumerate(zip(("train", "val", "test"), args.scenes)):
        frames = make_frames(count, args.seed * 1000 + offset, prefix=f"{split}")
        write_frames(f"{args.out}/{split}/frames.jsonl", frames)
        print(f"{split}: {count} scenes, {len(frames)} frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
