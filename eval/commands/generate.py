"""``vmnbench generate``: the synthetic dataset (highway-env scenes seen by synthetic sensors)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from eval.commands import positive_int
from eval.run_config import RunConfig
from vmn.datasets.synthetic import SPLITS

NAME = "generate"
HELP = "simulate scenes and write a sharded, resumable dataset of camera, LiDAR, ego pose, maps and tracks"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output directory (re-run to resume)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="parallel processes, one scene each (default: 1)")
    parser.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS),
                        help="generate only these splits (default: all); run again with more to complete")
    parser.add_argument("--shard", metavar="i/N", help="generate only shard i of N of the scenes (see vmn/shards.py); "
                        "the manifest is written when every shard's scenes are on disk")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from sim.dataset import generate_dataset, scene_plan
    from vmn.shards import parse_shard, shard_items

    shard = parse_shard(args.shard)
    plan = [item for item in scene_plan(config.data) if item[0] in args.splits]
    total = len(shard_items(plan, shard))
    start = time.perf_counter()
    done = []

    def progress(scene_id: str, timings: dict) -> None:
        done.append(timings.get("frames", 0))
        rate = sum(done) / max(time.perf_counter() - start, 1e-9)
        print(f"\r[{len(done)}/{total} new scenes] {scene_id}: {timings.get('frames', 0)} frames, "
              f"{rate:.1f} frames/s", end="", file=sys.stderr, flush=True)

    manifest = generate_dataset(config.tables, args.out, seed=args.seed, workers=args.workers, progress=progress,
                                shard=shard, splits=args.splits)
    if done:
        print(file=sys.stderr)
    if manifest is None:
        print(f"shard {args.shard}: {total} scenes on disk; other shards' scenes are missing, so no manifest yet "
              f"(the last shard to finish, or `vmnbench generate` without --shard, writes it)")
        return 0
    counts = manifest["counts"]
    for split, count in counts.items():
        elements = ", ".join(f"{k} {v}" for k, v in sorted(count["elements"].items()))
        print(f"{split}: {count['scenes']} scenes, {count['frames']} frames ({elements})")
    print(f"wrote {args.out / 'manifest.json'} ({time.perf_counter() - start:.1f} s)")
    return 0
