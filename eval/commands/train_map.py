"""``vmnbench train-map``: train VectorMapNet on a generated (or real) dataset."""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import torch

NAME = "train-map"
HELP = "train VectorMapNet ([map_model], [map_train]) on DATA's train split, validating on its val split"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="dataset root (what `vmnbench generate` wrote)")
    parser.add_argument("--out", required=True, type=Path, help="run directory: last.pt, map.pt, cards, run.json")
    parser.add_argument("--kind", default="synthetic", help="dataset kind (default: synthetic)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if it exists")
    parser.add_argument("--stop-after", type=int, default=None, metavar="EPOCHS",
                        help="stop after this many epochs in this call (resume later with --resume)")
    parser.add_argument("--init-from", type=Path, default=None, metavar="MAP_PT",
                        help="start from the weights of a finished map.pt with the same [map_model] "
                             "(a warm restart: fresh optimizer and schedule; recorded in the cards)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace, config: dict) -> int:
    from eval.config import git_commit, write_run_info
    from vmn.datasets import open_dataset
    from vmn.model.config import model_config, train_config
    from vmn.model.train import train

    if args.threads:
        torch.set_num_threads(args.threads)
    model_cfg, train_cfg = model_config(config.get("map_model")), train_config(config.get("map_train"))
    train_frames = open_dataset(args.data, split="train", kind=args.kind)
    val_frames = open_dataset(args.data, split="val", kind=args.kind)
    if len(train_frames) == 0:
        raise ValueError(f"{args.data}: the train split has no frames")
    write_run_info(args.out, config, args.seed, " ".join(["vmnbench"] + sys.argv[1:]))
    manifest = args.data / "manifest.json"
    card = {"data": str(args.data), "data_kind": args.kind,
            "data_manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None,
            "git_commit": git_commit()}
    summary = train(model_cfg, train_cfg, train_frames, val_frames, args.out, seed=args.seed, resume=args.resume,
                    progress=not args.no_progress, stop_after_epochs=args.stop_after, card=card,
                    init_from=args.init_from)
    if summary["complete"]:
        print(f"wrote {args.out / 'map.pt'} ({len(summary['history'])} epochs)")
    else:
        print(f"stopped after epoch {summary['history'][-1]['epoch']}; continue with --resume")
    return 0
