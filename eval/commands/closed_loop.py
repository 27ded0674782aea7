"""``vmnbench closed-loop``: drive episodes with the suite's planner on a map source and score them."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from eval.commands import positive_int
from eval.config import write_run_info
from eval.run_config import RunConfig
from forecasting.perturb import PERTURBATIONS
from vmn.io import atomic_output, write_json

NAME = "closed-loop"
DEFAULT_EPISODES = 10   # without --episodes or closed_loop.episodes
HELP = "drive highway-env episodes on a map source (gt, perturbed, pred, none) and score them like nuPlan"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map-source", choices=("gt", "perturbed", "pred", "none"),
                        help="overrides closed_loop.map_source")
    parser.add_argument("--perturbation", choices=PERTURBATIONS, help="with --map-source perturbed: the "
                        "degradation (overrides closed_loop.perturbation, default lateral_shift)")
    parser.add_argument("--strength", type=float, default=None,
                        help="with --map-source perturbed: its strength, above 0 (overrides closed_loop.strength)")
    parser.add_argument("--draws", choices=("episode", "coherent", "flickering"), default=None,
                        help="with --map-source perturbed: how the error is drawn over an episode (overrides "
                        "closed_loop.perturbation_draws): episode (default: perturb's draws from the episode "
                        "seed every step), coherent (the same world-tied error at every perception update) or "
                        "flickering (that kind of error drawn anew at every perception update)")
    parser.add_argument("--map-model", type=Path, default=None,
                        help="VectorMapNet checkpoint (map.pt) for --map-source pred: it maps the live sensors")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default: closed_loop.episodes)")
    parser.add_argument("--forecaster", type=Path, default=None,
                        help="forecast checkpoint (forecast-*.pt); default: constant velocity")
    parser.add_argument("--plots", type=int, default=3, help="trace plots of the first N episodes (default: 3)")
    parser.add_argument("--gif", action="store_true",
                        help="also an animated GIF of the first episode (OUT/figures/episode-SOURCE-000.gif)")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--resume", action="store_true",
                        help="keep the episodes an interrupted run with the same config, map source, models and "
                             "seed already drove (OUT/episodes*.progress.jsonl) and drive only the rest")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="episodes driven in parallel processes (default: 1; each uses one core)")
    parser.add_argument("--shard", metavar="i/N", help="drive only shard i of N of the episodes (see vmn/shards.py) "
                        "into OUT/episodes.shard-i-of-N.jsonl; the shard that finds all N files present writes "
                        "the merged episodes.jsonl and metrics.json")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    from sim.closedloop.perturbed_map import perturbed_setting_name
    from sim.closedloop.plots import animate_trace, plot_trace
    from sim.closedloop.progress import EpisodeLog, finished_episodes
    from sim.closedloop.runner import drive_episodes, summarize
    from vmn.shards import parse_shard, shard_items, shard_suffix

    episodes = args.episodes if args.episodes is not None else config.closed_loop_episodes
    episodes = DEFAULT_EPISODES if episodes is None else episodes
    loop_config = config.closed_loop
    if args.map_source:
        loop_config = replace(loop_config, map_source=args.map_source)
    if args.perturbation is not None or args.strength is not None or args.draws is not None:
        if loop_config.map_source != "perturbed":
            raise ValueError("--perturbation, --strength and --draws go with --map-source perturbed")
        loop_config = replace(loop_config, perturbation=args.perturbation or loop_config.perturbation,
                              strength=loop_config.strength if args.strength is None else args.strength,
                              perturbation_draws=args.draws or loop_config.perturbation_draws)
    planner = config.planner
    if episodes < 1:
        raise ValueError(f"--episodes: need at least 1, got {episodes}")
    forecaster = None
    if args.forecaster is not None:
        import forecasting

        forecaster = forecasting.load_model(args.forecaster)
    map_model = None
    if loop_config.map_source == "pred":
        if args.map_model is None:
            raise ValueError("--map-source pred needs --map-model map.pt")
        from vmn.model.checkpoint import load_model

        map_model = load_model(args.map_model, inference=config.map_inference)

    write_run_info(args.out, config, args.seed, " ".join(["vmnbench"] + sys.argv[1:]))
    (args.out / "figures").mkdir(parents=True, exist_ok=True)
    shard = parse_shard(args.shard)
    seeds = [args.seed + k for k in shard_items(range(episodes), shard)]
    key = _run_key(config, loop_config, args)
    progress_path = args.out / f"episodes{shard_suffix(shard)}.progress.jsonl"
    done = {r["seed"]: r for r in finished_episodes(progress_path, key)} if args.resume else {}
    if done:
        print(f"resuming: {len(done)} of {len(seeds)} episodes already driven ({progress_path})")
    with EpisodeLog(progress_path, key, [done[seed] for seed in seeds if seed in done]) as progress:
        for result, trace in drive_episodes(loop_config, [s for s in seeds if s not in done], forecaster, planner,
                                            map_model, config.sensors, args.workers,
                                            trace_seeds=range(args.seed, args.seed + max(args.plots,
                                                                                         int(args.gif)))):
            done[result["seed"]] = result
            progress.append(result)
            if trace is not None:
                k = result["seed"] - args.seed
                if k < args.plots:
                    plot_trace(trace, result, args.out / "figures" / f"trace-{loop_config.map_source}-{k:03d}.png")
                if args.gif and k == 0:
                    animate_trace(trace, result, args.out / "figures" / f"episode-{loop_config.map_source}-000.gif")
    results = [done[seed] for seed in seeds]
    with atomic_output(args.out / f"episodes{shard_suffix(shard)}.jsonl") as handle:
        handle.writelines(json.dumps(r) + "\n" for r in results)
    progress_path.unlink()
    if shard is not None:
        results = _merged_shards(args.out, shard[1])
        if results is None:
            print(f"shard {args.shard}: wrote {len(shard_items(range(episodes), shard))} episodes; "
                  f"waiting for the other shards to merge")
            return 0
        with atomic_output(args.out / "episodes.jsonl") as handle:
            handle.writelines(json.dumps(r) + "\n" for r in results)
    summary = summarize(results)
    setting = loop_config.map_source
    if setting == "perturbed":   # named as `vmnbench run` names its perturbed settings
        setting = perturbed_setting_name(loop_config)
    write_json(args.out / "metrics.json", {"schema_version": 1, "closed_loop": {setting: summary}})
    print(" ".join(f"{key}={value:.3f}" if isinstance(value, float) else f"{key}={value}"
                   for key, value in summary.items()))
    return 0


def _run_key(config: RunConfig, loop_config, args: argparse.Namespace) -> str:
    """What decides an episode's result: the config, the map source, the models, the seed."""
    from dataclasses import asdict

    from vmn.io import file_hash

    models = {name: file_hash(path) if path is not None and Path(path).is_file() else None
              for name, path in (("map_model", args.map_model), ("forecaster", args.forecaster))}
    return json.dumps({"config": config.tables, "loop": asdict(loop_config), "seed": args.seed, **models},
                      sort_keys=True, default=str)


def _merged_shards(out: Path, count: int) -> list[dict] | None:
    """Every shard's episodes in seed order, or None while a shard's file is missing."""
    from vmn.shards import shard_suffix

    paths = [out / f"episodes{shard_suffix((i, count))}.jsonl" for i in range(count)]
    if not all(p.is_file() for p in paths):
        return None
    results = [json.loads(line) for p in paths for line in p.read_text().splitlines() if line.strip()]
    return sorted(results, key=lambda r: r["seed"])
