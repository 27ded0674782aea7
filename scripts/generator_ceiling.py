"""How much of a VectorMapNet's map error is its polyline generator's: Chamfer mAP per layout of
the model's own maps, beside the maps its generator draws from the ground-truth classes and
keypoints (a perfect detector; every line scored by its mean vertex probability).

    .venv/bin/python scripts/generator_ceiling.py --checkpoint checkpoints/default/map.pt \\
        --data DATA [--split test] [--config configs/default.toml] [--score-threshold 0.1]

The second column is an upper bound on what a better detector alone could give; the gap between
it and 100 is the generator's. ``--config`` decodes with that config's inference settings (as
``predict-map --config`` does; e.g. the preset's vertex window), else with the checkpoint's.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vmn.datasets import open_dataset  # noqa: E402
from vmn.metrics import map_ap  # noqa: E402
from vmn.model.checkpoint import load_model  # noqa: E402
from vmn.model.generator import polyline_from_tokens  # noqa: E402
from vmn.model.predict import predict_frames  # noqa: E402
from vmn.types import MapElement, VectorMap  # noqa: E402

BATCH = 4


@torch.no_grad()
def maps_from_true_keypoints(model, frames) -> list[VectorMap]:
    """The generator's polylines for every ground-truth element, from its class and keypoints."""
    maps = []
    for start in range(0, len(frames), BATCH):
        chunk = [frames[i] for i in range(start, min(start + BATCH, len(frames)))]
        batch = model.encoder(chunk)
        bev = model.bev(batch)[0]
        owner = torch.cat([torch.full((len(t.labels),), b) for b, t in enumerate(batch.targets)])
        labels = torch.cat([t.labels for t in batch.targets])
        keypoints = torch.cat([t.keypoints for t in batch.targets])
        tokens, probs, coordinates = model.generator.generate(bev, owner, labels, keypoints)
        elements = [[] for _ in chunk]
        for i in range(len(labels)):
            pairs, vertex_scores = polyline_from_tokens(tokens[i], probs[i], coordinates[i])
            if len(pairs) >= 2:
                elements[int(owner[i])].append(MapElement(model.config.classes[int(labels[i])],
                                                          model.encoder.grid.dequantize(pairs.numpy()),
                                                          score=float(vertex_scores.mean())))
        maps += [VectorMap(f.frame_id, e, model.encoder.window) for f, e in zip(chunk, elements)]
    return maps


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--data", required=True, type=Path, help="a dataset root from `vmnbench generate`")
    parser.add_argument("--split", default="test")
    parser.add_argument("--config", type=Path, default=None,
                        help="a config whose [map_model] inference settings replace the checkpoint's")
    parser.add_argument("--score-threshold", type=float, default=None,
                        help="the detector's threshold for the model's own maps (default: the checkpoint's)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    inference = None
    if args.config is not None:
        from eval.config import load_config

        inference = load_config(args.config).map_inference
    model = load_model(args.checkpoint, inference=inference)
    if args.score_threshold is not None:
        model.config.detector.score_threshold = args.score_threshold
    frames = open_dataset(args.data, args.split)
    if len(frames) == 0:
        parser.error(f"{args.data}: the {args.split} split has no frames")
    frames = [frames[i] for i in range(len(frames))]
    own, ceiling = predict_frames(model, frames), maps_from_true_keypoints(model, frames)
    truth = [f.gt_map for f in frames]
    scenes = json.loads((args.data / "manifest.json").read_text())["splits"][args.split]
    layout = {s["scene_id"]: s.get("layout", "?") for s in scenes}
    groups = defaultdict(list)
    for i, frame in enumerate(frames):
        groups[layout.get(frame.frame_id.split("/")[0], "?")].append(i)
    print(f"{'layout':18s} {'frames':>6s} {'model':>6s} {'true keypoints':>15s}")
    for name, ids in sorted(groups.items()) + [("all", list(range(len(frames))))]:
        scores = [100 * map_ap([m[i] for i in ids], [truth[i] for i in ids], "chamfer")["mAP"] for m in (own, ceiling)]
        print(f"{name:18s} {len(ids):6d} {scores[0]:6.1f} {scores[1]:15.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
