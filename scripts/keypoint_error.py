"""How far a VectorMapNet's detected keypoints lie from the truth, along and across each element's
long axis: the error that ``map_model.generator.keypoint_noise`` imitates in training.

    .venv/bin/python scripts/keypoint_error.py --checkpoint checkpoints/default/map.pt \\
        --data DATA [--split val] [--gate 5.0]

Each frame's last-layer detections are matched one-to-one to its true elements (the training
loss's Hungarian matching). A pair counts when the detection's score passes the checkpoint's
threshold (the generator draws it at inference) and every keypoint coordinate is within
``--gate`` metres of the truth (a hit, not a query matched to a far-off line). The long axis is
the axis of the true keypoints' larger extent. A coordinate where the truth lies on the window's
edge (within one grid cell) is left out: lines leaving the window are cut there, and the detector
finds those cuts almost exactly. Spreads are robust standard deviations (1.4826 x the median
absolute deviation) and the 90th percentile of the absolute error, in metres, per class and over
all classes.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vmn.datasets import open_dataset  # noqa: E402
from vmn.model.checkpoint import load_model  # noqa: E402

BATCH = 4
MAD_TO_STD = 1.4826


@torch.no_grad()
def matched_errors(model, frames, gate: float) -> tuple[dict[str, list[np.ndarray]], int, int]:
    """Per class, the [k, 2] (along, across) errors in metres of every counted pair (NaN on the
    window's edge); and the counts of true elements and counted pairs."""
    size = np.array(model.criterion.window_size)
    edge = size / np.array(model.config.grid)                                        # [2] one cell, metres
    threshold = model.config.detector.score_threshold
    errors: dict[str, list[np.ndarray]] = {name: [] for name in model.config.classes}
    truths = counted = 0
    for start in range(0, len(frames), BATCH):
        batch = model.encoder([frames[i] for i in range(start, min(start + BATCH, len(frames)))])
        last = model.detector(model.bev(batch))[-1]
        for b, target in enumerate(batch.targets):
            truths += len(target.labels)
            rows, cols = model.criterion.matcher.match(last["logits"][b], last["keypoints"][b],
                                                       target.labels, target.keypoints)
            scores = last["logits"][b, rows].sigmoid().max(-1).values.numpy()
            found = last["keypoints"][b, rows].numpy() * size                       # [M, k, 2] metres
            true = target.keypoints[cols].numpy() * size
            for score, p, t, label in zip(scores, found, true, target.labels[cols].tolist()):
                error = p - t                                                      # [k, 2]
                if score <= threshold or np.abs(error).max() > gate:
                    continue
                error = np.where((t < edge) | (t > size - edge), np.nan, error)
                extent = t.max(0) - t.min(0)
                errors[model.config.classes[label]].append(error if extent[0] >= extent[1] else error[:, ::-1])
                counted += 1
    return errors, truths, counted


def spreads(values: np.ndarray) -> str:
    """'robust std / 90th percentile of |error|' of the finite values."""
    values = values[np.isfinite(values)]
    robust = MAD_TO_STD * np.median(np.abs(values - np.median(values)))
    return f"{robust:5.2f} / {np.percentile(np.abs(values), 90):5.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--data", required=True, type=Path, help="a dataset root from `vmnbench generate`")
    parser.add_argument("--split", default="val", help="the split to measure on (default: val)")
    parser.add_argument("--gate", type=float, default=5.0, help="metres; a pair further off on any "
                        "coordinate is a miss, not a keypoint error (default: 5)")
    args = parser.parse_args()
    if not args.gate > 0:
        parser.error(f"--gate: expected metres > 0, got {args.gate}")
    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    frames = open_dataset(args.data, args.split)
    if len(frames) == 0:
        parser.error(f"{args.data}: the {args.split} split has no frames")
    errors, truths, counted = matched_errors(model, frames, args.gate)
    print(f"{counted} of {truths} true elements have a detection within {args.gate:g} m ({args.split}, "
          f"{len(frames)} frames)")
    print(f"{'class':14s} {'pairs':>6s} {'along: std / p90 (m)':>21s} {'across: std / p90 (m)':>22s}")
    rows = [(name, found) for name, found in errors.items() if found]
    everything = [e for _, found in rows for e in found]
    for name, found in rows + ([("all", everything)] if everything else []):
        stacked = np.stack(found)                                                  # [M, k, 2]
        print(f"{name:14s} {len(found):6d} {spreads(stacked[..., 0]):>21s} {spreads(stacked[..., 1]):>22s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
