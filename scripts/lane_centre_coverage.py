"""How well the lane centres derived from a map's lines match its true centerlines, by layout.

    .venv/bin/python scripts/lane_centre_coverage.py --data data/synthetic-c4c324502c205b77 \
        --split val --every 3 [--lane-centres derived_connected]

From each frame's ground truth cut to dividers and boundaries, the forecaster's derivation
(``forecast_model.lane_centres``: "derived" or "derived_connected", ``vmn/lanes.py``) draws lane
centres; they are compared with the frame's own ``centerline`` elements. Printed per layout:

- recall: the share of true centre length with a derived centre within ``--radius`` m;
- precision: the share of derived centre length with a true centre within ``--radius`` m;
- and the derivation's time a frame.
"""
from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

from shapely.geometry import LineString
from shapely.ops import unary_union

from forecasting.frames_io import load_split
from forecasting.model import ForecastModelConfig
from vmn.lanes import LINE_CLASSES, derive_lane_centres
from vmn.types import VectorMap


def layouts_of(data: Path, split: str) -> dict[str, str]:
    """Scene id -> layout name, from the dataset's manifest."""
    manifest = json.loads((data / "manifest.json").read_text())
    return {scene["scene_id"]: scene["layout"] for scene in manifest["splits"][split]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a synthetic dataset root (with centerlines)")
    parser.add_argument("--split", default="val", help="split to read (default: val)")
    parser.add_argument("--every", type=int, default=1, help="every k-th frame (default: all)")
    parser.add_argument("--lane-centres", default="derived", choices=("derived", "derived_connected"))
    parser.add_argument("--radius", type=float, default=1.0, help="m within which a centre counts as found")
    args = parser.parse_args(argv)
    lane_config = ForecastModelConfig(lane_centres=args.lane_centres).lane_config
    layouts = layouts_of(args.data, args.split)
    frames = load_split(args.data, args.split)[::args.every]
    # Per layout: true length, true length found, derived length, derived length that is true.
    totals = defaultdict(lambda: [0.0, 0.0, 0.0, 0.0])
    seconds = 0.0
    for frame in frames:
        lines = VectorMap(frame.frame_id, [e for e in frame.gt_map.elements if e.label in LINE_CLASSES],
                          frame.gt_map.window)
        started = time.perf_counter()
        derived = [LineString(c.points) for c in derive_lane_centres(lines, lane_config)]
        seconds += time.perf_counter() - started
        truth = [LineString(e.points) for e in frame.gt_map.of_class("centerline")]
        if not truth:
            continue
        true_union = unary_union(truth)
        row = totals[layouts[frame.frame_id.split("/")[0]]]
        row[0] += true_union.length
        if derived:
            row[1] += true_union.intersection(unary_union(derived).buffer(args.radius)).length
            near_truth = true_union.buffer(args.radius)
            row[2] += sum(line.length for line in derived)
            row[3] += sum(line.intersection(near_truth).length for line in derived)
    print(f"{len(frames)} frames of {args.data.name}/{args.split}, lane centres {args.lane_centres}: "
          f"{1000 * seconds / max(len(frames), 1):.1f} ms a frame")
    overall = [sum(column) for column in zip(*totals.values())] if totals else [0.0] * 4
    for name, (true_m, found_m, derived_m, right_m) in [*sorted(totals.items()), ("all", overall)]:
        print(f"{name:16s} true {true_m:8.0f} m  recall {found_m / max(true_m, 1e-9):6.1%}  "
              f"precision {right_m / max(derived_m, 1e-9):6.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
