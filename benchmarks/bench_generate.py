"""Speed of `vmnbench generate`: frames/s with 1 and 2 workers, and seconds per frame of each stage.

    nice .venv/bin/python benchmarks/bench_generate.py [--config configs/default.toml] [--scenes 4]

Generates ``--scenes`` scenes of the config's [data]/[sensors] into temporary
directories (once with 1 worker, once with 2), checks that both give the same
bytes, and prints frames/s of each run, their ratio, and the per-stage times
(road building, traffic simulation, ground-truth map, LiDAR incl. the ground
raster, cameras, shard writing) measured inside the 1-worker run. Last, the
traffic simulation of a few unregulated scenes with the suite's roads (numpy
collision prefilter, boxed lane lookup) against stock highway-env roads, same
seeds, checking that both record the same tracks.
"""
from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

from eval.config import load_config
from sim.dataset import STAGES, generate_dataset
from sim.roads import build_road
from sim.static_map import build_static_map
from sim.traffic import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/default.toml")
    parser.add_argument("--scenes", type=int, default=4)
    args = parser.parse_args()
    config = load_config(args.config).with_table("data", train_scenes=args.scenes, val_scenes=0, test_scenes=0)
    results = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            manifest = generate_dataset(config.tables, tmp, seed=0, workers=workers)
            elapsed = time.perf_counter() - start
            digest = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(Path(tmp).rglob("*.npz")))).hexdigest()
            size = sum(p.stat().st_size for p in Path(tmp).rglob("*.npz"))
            if workers == 1:
                reading = read_speed(tmp)
        frames = manifest["counts"]["train"]["frames"]
        results[workers] = (frames, elapsed, manifest["timings"], digest, size)
        print(f"workers={workers}: {frames} frames in {elapsed:.1f} s = {frames / elapsed:.2f} frames/s "
              f"({size / frames / 1e3:.0f} kB/frame on disk)")
    print(f"speed-up 2 workers vs 1: {results[1][1] / results[2][1]:.2f}x; "
          f"same bytes: {results[1][3] == results[2][3]}")
    frames, _, timings, _, _ = results[1]
    print(f"per-frame stage times (1 worker, {frames} frames; ms/frame):")
    for stage in STAGES:
        print(f"  {stage:<11s} {1000 * timings.get(stage, 0.0) / frames:7.1f}")
    sensors = timings.get("lidar", 0.0) + timings.get("camera", 0.0)
    print(f"  {'sensors':<11s} {1000 * sensors / frames:7.1f}  (LiDAR + cameras)")
    for sensors, (count, seconds) in reading.items():
        print(f"reading the split with open_dataset(sensors={sensors}): {count / seconds:.0f} frames/s")
    simulation_baseline(config.data)


def read_speed(root) -> dict:
    from vmn.datasets import open_dataset

    out = {}
    for sensors in (False, True):
        start = time.perf_counter()
        frames = open_dataset(root, "train", sensors=sensors)
        count = sum(1 for _ in frames)
        out[sensors] = (count, time.perf_counter() - start)
    return out


def simulation_baseline(cfg) -> None:
    timings = {True: 0.0, False: 0.0}
    same = True
    for layout, seed in (("proc_road", 0), ("highway", 1), ("merge", 2)):
        records = {}
        for fast in (True, False):
            rng = np.random.default_rng(seed)
            scene = build_road(layout, rng)
            static = build_static_map(scene, rng, cfg.crossings_per_km, cfg.junction_crossing_prob, 0.0)
            start = time.perf_counter()
            records[fast] = simulate(scene, static, rng, warmup_s=cfg.warmup_s, duration_s=cfg.duration_s,
                                     hz=cfg.track_hz, substeps=cfg.sim_substeps, spacing=tuple(cfg.vehicle_spacing),
                                     truck_fraction=cfg.truck_fraction, van_fraction=cfg.van_fraction,
                                     pedestrian_rate=cfg.pedestrians_per_crossing_min, fast=fast)
            timings[fast] += time.perf_counter() - start
        same &= bool(np.array_equal(records[True].x, records[False].x))
    print(f"simulation, 3 scenes: suite roads {timings[True]:.2f} s, stock highway-env {timings[False]:.2f} s "
          f"({timings[False] / timings[True]:.2f}x), identical tracks: {same}")


if __name__ == "__main__":
    main()
