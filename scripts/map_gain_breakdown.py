"""Where a map forecaster gains on a no-map one: per split, by future shape and by map reach.

    .venv/bin/python scripts/map_gain_breakdown.py --data data/synthetic-e289fe890a29d326 \
        checkpoints/default/forecast-none.pt checkpoints/default/forecast-gt.pt [--train-frames 600]

Both models are scored on the same agents (the map model with the ground-truth map), on the
test split and on every k-th training frame (cut at the frame times only, so these are samples
the models trained on). Printed per group: the agents, both minFDEs and the map's gain. Groups:

- future shape: "straight" when the true endpoint lies within 1 m of the agent's heading line;
- map reach: how far the perception window reaches along the agent's heading, as a fraction of
  the distance to its true endpoint (below 0.25: the agent is about to leave the mapped area).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from forecasting.frames_io import load_split
from forecasting.inference import load_model
from forecasting.map_sources import build_map_source
from forecasting.samples import extract_samples
from forecasting.transforms import apply, invert, se2_from_pose

REACH_BINS = ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, np.inf))
STRAIGHT_M = 1.0


def final_displacement(model, samples) -> np.ndarray:
    """[M] the best of the K endpoints' distance to the true endpoint."""
    trajectories, _ = model.predict_samples(samples)
    future = np.stack([s.future for s in samples])
    return np.linalg.norm(trajectories[:, :, -1] - future[:, None, -1], axis=-1).min(axis=1)


def window_corners(sample, frame) -> np.ndarray:
    """[4, 2] the frame's perception window (a box in the ego frame) in the sample's agent frame."""
    w = frame.gt_map.window
    box = np.array([[w.xmin, w.ymin], [w.xmax, w.ymin], [w.xmax, w.ymax], [w.xmin, w.ymax]])
    return apply(invert(sample.world_from_agent) @ se2_from_pose(frame.ego_pose), box)


def window_reach(corners: np.ndarray) -> float:
    """Distance from the agent (origin) along +x to the border of the window [4, 2] (0 outside)."""
    reach = np.inf
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        if abs(b[1] - a[1]) < 1e-9:
            continue
        t = -a[1] / (b[1] - a[1])
        x = a[0] + t * (b[0] - a[0])
        if 0.0 <= t <= 1.0 and x > 0.0:
            reach = min(reach, x)
    return 0.0 if np.isinf(reach) else float(reach)


def breakdown(none_model, map_model, frames) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    no_map = extract_samples(frames, build_map_source("none"), none_model.data_config)
    with_map = extract_samples(frames, build_map_source("gt"), map_model.data_config)
    none_fde, map_fde = final_displacement(none_model, no_map), final_displacement(map_model, with_map)
    endpoint = np.stack([s.future[-1] for s in with_map])
    by_id = {frame.frame_id: frame for frame in frames}
    reach = np.array([window_reach(window_corners(s, by_id[s.frame_id])) for s in with_map])
    fraction = reach / np.maximum(np.linalg.norm(endpoint, axis=1), 1.0)
    straight = np.abs(endpoint[:, 1]) < STRAIGHT_M
    groups = [("all", np.ones(len(endpoint), dtype=bool)), ("straight future", straight),
              ("curved future", ~straight)]
    groups += [(f"map reach {lo:g}-{hi:g} x endpoint", (fraction >= lo) & (fraction < hi)) for lo, hi in REACH_BINS]
    return [(name, mask, none_fde, map_fde) for name, mask in groups]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("none_model", type=Path, help="a no-map forecaster (model.pt)")
    parser.add_argument("map_model", type=Path, help="a forecaster trained with a map, scored with the GT map")
    parser.add_argument("--data", type=Path, required=True, help="dataset root (what `vmnbench generate` wrote)")
    parser.add_argument("--train-frames", type=int, default=600, help="about this many training frames (default 600)")
    args = parser.parse_args(argv)
    none_model, map_model = load_model(args.none_model), load_model(args.map_model)
    if none_model.uses_map or not map_model.uses_map:
        parser.error("give a no-map forecaster first, then a map forecaster")
    for split in ("test", "train"):
        frames = load_split(args.data, split)
        if split == "train":
            frames = frames[::max(1, len(frames) // args.train_frames)]
        print(f"{split} ({len(frames)} frames)")
        for name, mask, none_fde, map_fde in breakdown(none_model, map_model, frames):
            if mask.any():
                a, b = none_fde[mask].mean(), map_fde[mask].mean()
                print(f"  {name:28s} {mask.sum():5d} agents  minFDE no map {a:.3f}  map {b:.3f}  "
                      f"gain {100 * (1 - b / a):+.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
