"""``vmnbench train-map``: train VectorMapNet on a generated (or real) dataset."""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset

from eval.commands import positive_int
from eval.run_config import RunConfig
from vmn.datasets import KINDS
from vmn.device import add_device_argument

NAME = "train-map"
HELP = "train VectorMapNet ([map_model], [map_train]) on DATA's train split, validating on its val split"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="dataset root (what `vmnbench generate` wrote)")
    parser.add_argument("--extra-data", action="append", type=Path, default=[], metavar="DIR",
                        help="another dataset root whose train split joins DATA's (repeatable; e.g. scenes "
                             "generated with another --seed); validation stays on DATA's val split")
    parser.add_argument("--out", required=True, type=Path, help="run directory: last.pt, map.pt, cards, run.json")
    parser.add_argument("--kind", default="synthetic", choices=KINDS,
                        help="dataset kind: synthetic (what `vmnbench generate` writes; the default), av2 (an "
                             "Argoverse 2 sensor log) or nuscenes (a nuScenes root)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if it exists")
    parser.add_argument("--stop-after", type=int, default=None, metavar="EPOCHS",
                        help="stop after this many epochs in this call (resume later with --resume)")
    parser.add_argument("--init-from", type=Path, default=None, metavar="MAP_PT",
                        help="start from the weights of a finished map.pt with the same [map_model], where only "
                             "inference settings, dropout, vertex noise and the generator's box sampling may differ "
                             "(a warm restart: fresh optimizer and schedule; recorded in the cards)")
    parser.add_argument("--bev-features", type=Path, default=None, metavar="DIR",
                        help="the training frames' cached BEV features (`vmnbench predict-map --split train "
                             "--bev-out DIR` with the --init-from checkpoint), read by stage 3 "
                             "(map_train.generator_epochs); without it stage 3 writes its own into OUT/bev-train")
    add_device_argument(parser)
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from eval.config import git_commit, write_run_info
    from vmn.datasets import open_dataset
    from vmn.model.bev_features import BevFeatures
    from vmn.model.train import train

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    model_cfg, train_cfg = config.map_model, config.map_train
    roots = [args.data, *args.extra_data]
    splits = [open_dataset(root, split="train", kind=args.kind) for root in roots]
    for root, frames in zip(roots, splits):
        if len(frames) == 0:
            raise ValueError(f"{root}: the train split has no frames")
    train_frames = splits[0] if len(splits) == 1 else ConcatDataset(splits)
    val_frames = open_dataset(args.data, split="val", kind=args.kind)
    write_run_info(args.out, config, args.seed, " ".join(["vmnbench"] + sys.argv[1:]))
    card = {"data": str(args.data), "data_kind": args.kind, "data_manifest_sha256": _manifest_hash(args.data),
            "git_commit": git_commit()}
    if args.extra_data:
        card["extra_data"] = [{"data": str(root), "data_manifest_sha256": _manifest_hash(root),
                               "train_frames": len(frames)} for root, frames in zip(args.extra_data, splits[1:])]
    bev_features = None
    if args.bev_features is not None:
        if not train_cfg.generator_epochs:
            raise ValueError("--bev-features: only stage 3 reads it, and this schedule has none "
                             "(set map_train.generator_epochs)")
        bev_features = BevFeatures(args.bev_features)
        card["bev_features"] = str(args.bev_features)
    summary = train(model_cfg, train_cfg, train_frames, val_frames, args.out, seed=args.seed, resume=args.resume,
                    progress=not args.no_progress, stop_after_epochs=args.stop_after, card=card,
                    init_from=args.init_from, device=args.device, bev_features=bev_features)
    if summary["complete"]:
        print(f"wrote {args.out / 'map.pt'} ({len(summary['history'])} epochs)")
    else:
        print(f"stopped after epoch {summary['history'][-1]['epoch']}; continue with --resume")
    return 0


def _manifest_hash(root: Path) -> str | None:
    manifest = root / "manifest.json"
    return hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None
