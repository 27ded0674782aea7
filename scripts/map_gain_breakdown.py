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
from forecasting.map_sources import NoMap, forecaster_source
from forecasting.metrics import forecast_errors
from forecasting.samples import extract_samples
from forecasting.transforms import invert, se2_from_pose, yaw_of
from vmn.types import Window

REACH_BINS = ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, np.inf))
STRAIGHT_M = 1.0


def min_fde(model, samples) -> np.ndarray:
    """[M] each sample's minFDE."""
    trajectories, probabilities = model.predict_samples(samples)
    return forecast_errors(trajectories, probabilities, np.stack([s.future for s in samples]))["minFDE"]


def window_reach(window: Window, position: np.ndarray, heading: float) -> float:
    """Distance from ``position`` (ego frame) along ``heading`` to the border of ``window`` (0 past it)."""
    exits = []
    for step, at, low, high in zip((np.cos(heading), np.sin(heading)), position,
                                   (window.xmin, window.ymin), (window.xmax, window.ymax)):
        if abs(step) > 1e-12:
            exits.append(((high if step > 0 else low) - at) / step)
    return max(0.0, min(exits))


def breakdown(none_model, map_model, frames) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    no_map = extract_samples(frames, NoMap(), none_model.data_config)
    # The ground truth as the map model reads it: its class set, its derived lane centres.
    with_map = extract_samples(frames, forecaster_source(map_model.model.config, "gt"), map_model.data_config)
    none_fde, map_fde = min_fde(none_model, no_map), min_fde(map_model, with_map)
    endpoint = np.stack([s.future[-1] for s in with_map])
    by_id = {frame.frame_id: frame for frame in frames}
    reach = []
    for sample in with_map:
        frame = by_id[sample.frame_id]
        ego_from_agent = invert(se2_from_pose(frame.ego_pose)) @ sample.world_from_agent
        reach.append(window_reach(frame.gt_map.window, ego_from_agent[:2, 2], yaw_of(ego_from_agent)))
    reach = np.array(reach)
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
    parser.add_argument("--split", action="append", choices=("test", "train"),
                        help="a split to break down (repeatable; default: test, then a sample of train)")
    args = parser.parse_args(argv)
    none_model, map_model = load_model(args.none_model), load_model(args.map_model)
    if none_model.uses_map or not map_model.uses_map:
        parser.error("give a no-map forecaster first, then a map forecaster")
    for split in args.split or ("test", "train"):
        try:
            frames = load_split(args.data, split)
        except ValueError as err:   # e.g. a tracks-only test split without its train split
            parser.exit(2, f"error: {err}\n")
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
