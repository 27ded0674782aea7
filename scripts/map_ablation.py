"""The paper's VectorMapNet ablations on a generated dataset: train, predict and score each variant.

    .venv/bin/python scripts/map_ablation.py --study keypoint --config configs/default.toml \
        --data DATA --out runs/ablation-keypoint [--set map_train.epochs=7 ...] [--threads 1]

Studies (the paper's Table 5 and Appendix Table 8):

- ``keypoint``: the detector's keypoint representation, bbox (k = 2), SME (k = 3), extreme (k = 4);
- ``sampling``: how ground-truth polylines are resampled into vertex tokens, by curvature (the
  nuScenes way, the default) or at fixed 1 m intervals.

Each variant is the config with one ``--set`` more, trained from scratch with the same seed and
schedule by ``vmnbench train-map`` into ``OUT/<variant>/``, predicted on the test split and scored
with ``vmnbench evaluate``. An interrupted study resumes: training continues from its last epoch
and finished steps are not redone. ``OUT/table.md`` holds the Chamfer and Fréchet AP per class.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from eval.cli import main as vmnbench  # noqa: E402
from vmn.io import atomic_output  # noqa: E402
from vmn.types import MAP_CLASSES  # noqa: E402

STUDIES = {
    "keypoint": ("map_model.detector.keypoint", ("bbox", "sme", "extreme")),
    "sampling": ("map_model.generator.sampling", ("curvature", "fixed")),
}


def run_variant(key: str, value: str, args: argparse.Namespace) -> dict:
    """Train, predict and score one variant; returns its ``evaluate`` metrics."""
    run_dir = args.out / value
    common = ["--config", str(args.config), "--seed", str(args.seed)]
    overrides = [item for setting in (*args.set, f'{key}="{value}"') for item in ("--set", setting)]
    threads = ["--threads", str(args.threads)] if args.threads else []
    if not (run_dir / "map.pt").is_file():
        _check(vmnbench(["train-map", *common, *overrides, "--data", str(args.data), "--out", str(run_dir),
                         "--resume", "--no-progress", *threads]), f"train-map ({value})")
    predictions = run_dir / "pred-test.jsonl"
    if not predictions.is_file():
        _check(vmnbench(["predict-map", *common, "--checkpoint", str(run_dir / "map.pt"), "--data", str(args.data),
                         "--split", "test", "--out", str(predictions), *threads]), f"predict-map ({value})")
    scores = run_dir / "eval" / "metrics.json"
    if not scores.is_file():
        _check(vmnbench(["evaluate", "--pred", str(predictions), "--gt", str(args.data), "--split", "test",
                         "--out", str(scores.parent)]), f"evaluate ({value})")
    return json.loads(scores.read_text())["map"]


def _check(status: int, step: str) -> None:
    if status != 0:
        raise SystemExit(f"error: {step} failed (exit status {status})")


def table(study: str, results: dict[str, dict]) -> str:
    """Markdown: one row per variant, AP in % per class and the mean, Chamfer then Fréchet."""
    header = "| " + study + " | " + " | ".join(f"Chamfer {c}" for c in MAP_CLASSES) + " | Chamfer mAP | " + \
             " | ".join(f"Fréchet {c}" for c in MAP_CLASSES) + " | Fréchet mAP |"
    lines = [header, "|" + "---|" * (2 * len(MAP_CLASSES) + 3)]
    for value, metrics in results.items():
        cells = []
        for metric in ("chamfer", "frechet"):
            cells += [f"{100 * metrics[metric]['per_class'][c]['AP']:.1f}" for c in MAP_CLASSES]
            cells.append(f"**{100 * metrics[metric]['mAP']:.1f}**")
        lines.append(f"| {value} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", required=True, choices=sorted(STUDIES), help="which ablation")
    parser.add_argument("--config", required=True, type=Path, help="base config (e.g. configs/default.toml)")
    parser.add_argument("--data", required=True, type=Path, help="a `vmnbench generate` dataset")
    parser.add_argument("--out", required=True, type=Path, help="study folder: one run folder per variant")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override for every variant, e.g. map_train.epochs=7 (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every variant (default: 0)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    for path, what in ((args.config, "config"), (args.data / "manifest.json", "dataset manifest")):
        if not path.is_file():
            raise SystemExit(f"error: {path}: no such {what}")
    key, values = STUDIES[args.study]
    results = {value: run_variant(key, value, args) for value in values}
    text = table(args.study, results)
    with atomic_output(args.out / "table.md") as handle:
        handle.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
