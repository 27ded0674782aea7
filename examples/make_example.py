"""Write the small example shipped in ``examples/``: ground-truth maps and noisy "predictions".

    python examples/make_example.py        # rewrites examples/gt.jsonl and examples/pred.jsonl

The ground truth is a straight road seen from 20 ego positions: two boundaries,
lane dividers and a pedestrian crossing. The predictions jitter and shift it, drop
some elements and add false positives, so every AP is somewhere between 0 and 1.
It is a file-format example for ``vmnbench evaluate``, not a benchmark result.
"""
from pathlib import Path

import numpy as np

from vmn.geometry import clip_polyline
from vmn.io import write_maps
from vmn.types import DEFAULT_WINDOW, MapElement, VectorMap

SEED = 7
NUM_FRAMES = 20
LANE_WIDTH = 3.5
NUM_LANES = 3


def ground_truth(frame: int, rng: np.random.Generator) -> VectorMap:
    offset = -rng.uniform(0.0, LANE_WIDTH)  # the ego drives in some lane, at some lateral position
    xs = np.linspace(-40.0, 40.0, 9)
    elements = []
    for lane in range(NUM_LANES + 1):
        y = offset + (lane - 1) * LANE_WIDTH
        label = "boundary" if lane in (0, NUM_LANES) else "divider"
        line = np.stack([xs, np.full_like(xs, y)], axis=1)
        elements += [MapElement(label, piece) for piece in clip_polyline(line, DEFAULT_WINDOW)]
    crossing_x = rng.uniform(-20.0, 20.0)
    y0, y1 = offset - LANE_WIDTH, offset + (NUM_LANES - 1) * LANE_WIDTH
    crossing = np.array([[crossing_x, y0], [crossing_x + 4, y0], [crossing_x + 4, y1], [crossing_x, y1],
                         [crossing_x, y0]])
    elements += [MapElement("ped_crossing", piece)
                 for piece in clip_polyline(crossing, DEFAULT_WINDOW, closed_as_polygon=True)]
    return VectorMap(f"example-0000/{frame:06d}", elements)


def predict(gt: VectorMap, rng: np.random.Generator) -> VectorMap:
    elements = []
    for element in gt.elements:
        if rng.random() < 0.15:
            continue  # missed element
        shift = rng.normal(0.0, 0.4, size=2)
        points = element.points + shift + rng.normal(0.0, 0.1, size=element.points.shape)
        if element.is_closed:
            points[-1] = points[0]
        elements.append(MapElement(element.label, points, score=float(rng.uniform(0.3, 1.0)),
                                   point_scores=rng.uniform(0.5, 1.0, size=len(points))))
    for _ in range(rng.integers(0, 3)):  # false positives
        start = rng.uniform([-30, -15], [20, 15])
        points = np.stack([start, start + rng.uniform([5, -2], [10, 2])])
        elements.append(MapElement(str(rng.choice(["divider", "boundary"])), points,
                                   score=float(rng.uniform(0.0, 0.6))))
    return VectorMap(gt.frame_id, elements)


def main() -> None:
    rng = np.random.default_rng(SEED)
    gts = [ground_truth(i, rng) for i in range(NUM_FRAMES)]
    preds = [predict(gt, rng) for gt in gts]
    here = Path(__file__).resolve().parent
    write_maps(here / "gt.jsonl", gts)
    write_maps(here / "pred.jsonl", preds)


if __name__ == "__main__":
    main()
