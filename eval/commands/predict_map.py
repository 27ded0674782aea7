"""``vmnbench predict-map``: run a trained VectorMapNet over a split and write JSON Lines maps."""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import torch

from eval.commands import positive_int
from eval.run_config import RunConfig
from vmn.device import add_device_argument

NAME = "predict-map"
HELP = "predict vectorized maps with a VectorMapNet checkpoint; writes JSON Lines for `vmnbench evaluate`"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, help="map.pt from `vmnbench train-map`")
    parser.add_argument("--data", "--root", dest="data", required=True, type=Path, metavar="ROOT",
                        help="dataset root (--root is the same option)")
    parser.add_argument("--split", default="test", help="split to predict (default: test)")
    parser.add_argument("--out", required=True, type=Path, help="output maps, JSON Lines")
    parser.add_argument("--kind", "--dataset", dest="kind", default="synthetic",
                        help="dataset kind: synthetic (default), av2 (one sensor log) or nuscenes "
                             "(--dataset is the same option)")
    parser.add_argument("--batch-size", type=positive_int, default=4, help="frames a batch (default: 4)")
    add_device_argument(parser)
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="processes of one torch thread each, one batch at a time (default: 1); on a "
                             "small CPU model more processes beat more threads")
    parser.add_argument("--bev-out", type=Path, default=None, metavar="DIR",
                        help="also write each frame's level-0 BEV features (float16, one .npy and its .json "
                             "card per shard; vmn/model/bev_features.py) into DIR, from the same encoder pass")
    parser.add_argument("--shard", metavar="i/N", help="predict only shard i of N of the frames (see vmn/shards.py); "
                        "the shards' files together cover the split, and `vmnbench run --pred-maps` or "
                        "`vmnbench evaluate --pred` take them all")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from vmn.datasets import open_dataset
    from vmn.io import write_maps
    from vmn.model import load_model, predict_frames
    from vmn.model.bev_features import BevFeatureWriter
    from vmn.shards import ShardView, parse_shard, shard_suffix

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    # The inference settings that --config and --set name (vmn.model.config.INFERENCE_FIELDS: score
    # threshold, element cap, decoding, top-p, vertex window, extent rescoring) replace the
    # checkpoint's own; the others keep the checkpoint's.
    model = load_model(args.checkpoint, inference=config.map_inference).to(args.device)
    shard = parse_shard(args.shard)
    frames = open_dataset(args.data, split=args.split, kind=args.kind)
    if len(frames) == 0:
        raise ValueError(f"{args.data}: the {args.split} split has no frames")
    frames = ShardView(frames, shard)
    writer = None
    if args.bev_out is not None:
        checkpoint_sha256 = hashlib.sha256(args.checkpoint.read_bytes()).hexdigest()
        writer = BevFeatureWriter(args.bev_out, model, len(frames), shard_suffix(shard), checkpoint_sha256)
    maps = predict_frames(model, frames, args.batch_size, progress=True, workers=args.workers,
                          seed=args.seed, bev_writer=writer)   # only top-p decoding draws random numbers
    write_maps(args.out, maps)
    print(f"wrote {args.out} ({len(maps)} frames, {sum(len(m.elements) for m in maps)} elements)")
    if writer is not None:
        path = writer.close()
        print(f"wrote {path} ({len(maps)} frames, {path.stat().st_size / 2**20:.1f} MiB)")
    return 0
