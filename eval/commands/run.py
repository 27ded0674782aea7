"""``vmnbench run``: the whole benchmark from one config (see ``eval/benchmark.py``)."""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from eval.commands import positive_int
from eval.run_config import RunConfig
from vmn.device import add_device_argument

NAME = "run"
HELP = ("the whole benchmark: data, VectorMapNet, forecasters with no / ground-truth / predicted maps, "
        "sensitivity sweep, closed loop; writes metrics.json, report.md and figures/")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="run directory")
    parser.add_argument("--retrain", action="store_true",
                        help="rebuild every stage from scratch, ignoring shipped checkpoints and earlier stages")
    parser.add_argument("--pred-maps", type=Path, nargs="+",
                        help="score these predicted maps (JSON Lines covering the train, val and test frames; "
                             "several files, e.g. the shards of `predict-map --shard`, are merged) "
                             "instead of the built-in VectorMapNet")
    parser.add_argument("--workers", type=positive_int,
                        help="parallel processes for data generation, map prediction, forecaster training, the "
                             "sensitivity sweep and the closed loop (sets benchmark.workers; the default config has 2)")
    parser.add_argument("--executor", choices=("local", "ray"),
                        help="where those stages run: local processes, or Ray tasks (forecaster training stays "
                             'local; sets benchmark.executor; needs pip install "vmnbench[ray]")')
    parser.add_argument("--ray-address", metavar="ADDRESS",
                        help="the Ray cluster to run them on, e.g. auto or ray://head:10001 (sets benchmark.executor "
                             "to ray and benchmark.ray_address; without it, RAY_ADDRESS, else a cluster started here)")
    add_device_argument(parser, default=None, help="where the models train and VectorMapNet predicts: cpu (the "
                        "default config's), cuda, cuda:N or auto (sets benchmark.device); the sweep and closed "
                        "loop stay on the CPU")
    parser.add_argument("--real-data", type=Path, metavar="AV2_ROOT",
                        help="a folder of Argoverse 2 sensor logs: add the real-data section to the report "
                             "(sets benchmark.real_data)")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    # Here, not at the top: eval.benchmark loads every stage (torch, highway-env), which --help need not.
    from eval.benchmark import run_benchmark

    smoke_test = config.preset.smoke_test   # checked before the work, printed after it
    if args.config is None:
        raise ValueError("--config: a benchmark needs a config, e.g. --config default (the shipped "
                         "configs/default.toml) or a TOML file of your own")
    if args.workers is not None:
        config = config.with_table("benchmark", workers=args.workers)
    if args.executor is not None:
        config = config.with_table("benchmark", executor=args.executor)
    if args.ray_address is not None:
        if args.executor == "local":
            raise ValueError("--ray-address: a Ray cluster's address is for --executor ray")
        config = config.with_table("benchmark", executor="ray", ray_address=args.ray_address)
    if args.device is not None:
        config = config.with_table("benchmark", device=str(args.device))
    if args.real_data is not None:
        if not args.real_data.is_dir():
            raise FileNotFoundError(f"--real-data {args.real_data}: no such folder")
        config = config.with_table("benchmark", real_data=str(args.real_data))
    metrics = run_benchmark(config, args.out, seed=args.seed, retrain=args.retrain, pred_maps=args.pred_maps,
                            config_path=args.config, command=shlex.join(["vmnbench"] + sys.argv[1:]))
    f = metrics["forecasting"]
    print(f"map mAP: chamfer {100 * metrics['map']['chamfer']['mAP']:.1f}, "
          f"frechet {100 * metrics['map']['frechet']['mAP']:.1f}")
    for source in config.benchmark.forecast_settings:
        print(f"{source:>5}: minADE {f[source]['minADE']:.3f}  minFDE {f[source]['minFDE']:.3f}  "
              f"MR {100 * f[source]['MR']:.1f}%")
    if smoke_test:
        print("a smoke test ([preset] smoke_test = true): these numbers show that the pipeline runs, "
              "not how good a map is")
    print(f"wrote {args.out / 'metrics.json'} and {args.out / 'report.md'}")
    return 0
