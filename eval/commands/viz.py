"""``vmnbench viz``: a PNG of one dataset frame (cameras with the ground truth projected, LiDAR BEV)."""
from __future__ import annotations

import argparse
from pathlib import Path

from eval.run_config import RunConfig

NAME = "viz"
HELP = "draw one frame of a generated dataset: six cameras with ground truth projected, LiDAR bird's-eye view"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="dataset directory (vmnbench generate --out)")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"),
                        help="the split whose frames --frame counts (default: test)")
    parser.add_argument("--frame", default="0", help="frame index in the split, or a frame id (scene-0007/000012)")
    parser.add_argument("--out", required=True, type=Path, help="PNG file to write")
    parser.add_argument("--centerlines", action="store_true", help="also draw lane centre lines")
    parser.add_argument("--dpi", type=int, default=110, help="resolution of the PNG (default: 110)")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from sim.viz import frame_figure
    from vmn.datasets import open_dataset

    dataset = open_dataset(args.data, args.split)
    if args.frame.isdigit():
        index = int(args.frame)
    else:
        ids = dataset.frame_ids
        if args.frame not in ids:
            raise ValueError(f"--frame: no frame {args.frame!r} in the {args.split} split")
        index = ids.index(args.frame)
    if not 0 <= index < len(dataset):
        raise ValueError(f"--frame: index {index} out of range (the {args.split} split has {len(dataset)} frames)")
    frame = dataset[index]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    frame_figure(frame, args.out, centerlines=args.centerlines, dpi=args.dpi)
    print(f"wrote {args.out} ({frame.frame_id})")
    return 0
