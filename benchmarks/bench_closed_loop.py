"""Time per closed-loop step, by stage, for each map source; the real-time factor at 10 Hz.

    .venv/bin/python benchmarks/bench_closed_loop.py [--config configs/default.toml] [--map-model map.pt]
        [--episodes 2] [--duration 10]

Without ``--map-model`` the ``pred`` source uses an untrained VectorMapNet of the
config's size: its maps are useless but its cost is the real one.
"""
from __future__ import annotations

import argparse
import platform
import time
from dataclasses import replace

from eval.config import load_config
from sim.closedloop.env import MapClosedLoopEnv
from sim.closedloop.runner import drive_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/default.toml")
    parser.add_argument("--map-model", default=None)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--sources", default="gt,none,pred")
    args = parser.parse_args()
    config = load_config(args.config)
    base = replace(config.closed_loop, duration_s=args.duration)
    if args.map_model:
        from vmn.model.checkpoint import load_model

        model = load_model(args.map_model)
    else:
        from vmn.model.vectormapnet import VectorMapNet

        model = VectorMapNet(config.map_model).eval()
    print(f"{args.config}, {args.episodes} episodes of {args.duration:g} s per source; "
          f"{platform.machine()}, python {platform.python_version()}")
    for source in args.sources.split(","):
        env = MapClosedLoopEnv(replace(base, map_source=source), map_model=model,
                               sensors=config.sensors)
        totals, steps, wall = {}, 0, 0.0
        for k in range(args.episodes):
            started = time.perf_counter()
            result = drive_episode(env, seed=k)
            wall += time.perf_counter() - started
            steps += result["steps"]
            for stage, seconds in result["seconds"].items():
                totals[stage] = totals.get(stage, 0.0) + seconds
        per_step = {stage: 1000 * seconds / steps for stage, seconds in totals.items() if seconds > 0}
        loop_ms = sum(per_step.values())
        print(f"{source:>5}: {loop_ms:6.1f} ms per 0.1 s step in the loop "
              f"({100 / loop_ms:.2f}x real time); by stage (ms): "
              + ", ".join(f"{stage} {ms:.1f}" for stage, ms in per_step.items())
              + f"; wall per episode incl. reset and reference {wall / args.episodes:.1f} s")


if __name__ == "__main__":
    main()
