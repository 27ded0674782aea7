"""What writing the BEV features costs `predict-map`: the same frames predicted with and without
``--bev-out`` (``predict_frames(..., bev_writer=...)``), alternately, in one process.

    .venv/bin/python benchmarks/bench_bev_export.py --checkpoint checkpoints/default/map.pt \\
        --data DATA [--split test] [--frames 120] [--repeats 3]

One torch thread, batches of 4, the checkpoint's inference settings. Times are process CPU
seconds (user + system: copying the features into the page cache is system time; the file is
flushed inside the timed call), medians over ``--repeats``; the ratio is the cost of predicting
with the export over without. The file size per frame is printed too.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from vmn.datasets import open_dataset
from vmn.model.bev_features import BevFeatureWriter
from vmn.model.checkpoint import load_model
from vmn.model.predict import predict_frames


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    dataset = open_dataset(args.data, args.split)
    frames = [dataset[i] for i in range(min(args.frames, len(dataset)))]
    if not frames:
        parser.error(f"{args.data}: the {args.split} split has no frames")

    sizes: list[float] = []   # bytes a frame, one per exported run

    def plain() -> None:
        predict_frames(model, frames)

    def exported() -> None:
        with tempfile.TemporaryDirectory() as folder:
            writer = BevFeatureWriter(folder, model, len(frames))
            predict_frames(model, frames, bev_writer=writer)
            size = writer.close().stat().st_size
            sizes.append(size / len(frames))

    plain()   # warm-up
    times = {"predict-map": [], "predict-map --bev-out": []}
    for _ in range(args.repeats):
        for name, fn in (("predict-map", plain), ("predict-map --bev-out", exported)):
            start = time.process_time()
            fn()
            times[name].append(time.process_time() - start)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, "
          f"{len(frames)} frames of {args.data.name}/{args.split}")
    medians = {name: statistics.median(values) for name, values in times.items()}
    for name, value in medians.items():
        print(f"  {name:24s} {1000 * value / len(frames):7.1f} ms a frame")
    print(f"  ratio {medians['predict-map --bev-out'] / medians['predict-map']:.3f}; "
          f"{statistics.median(sizes) / 1000:.0f} KB a frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
