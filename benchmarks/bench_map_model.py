"""VectorMapNet on a CPU: one training step with each generator memory design, cached vs
uncached parallel decoding, and per-frame inference latency by stage.

    .venv/bin/python benchmarks/bench_map_model.py [--threads 2] [--repeats 3] [--seed 0]

The model is the CPU preset (``configs/default.toml``, fusion). Training batches are 4
synthetic frames with 24 polylines of 30 vertices each (61 tokens, as in the design's
cost notes); ``memory = "full"`` cross-attends the whole 25 x 50 BEV map per polyline,
``memory = "box"`` 8 x 8 features sampled in the element's keypoint box. Decoding
times 35 polylines x 64 vertices with and without the key/value cache, checks the
greedy tokens agree, and prints the ratio. Weights are random: times do not depend
on them, except where a line stops, which the benchmark fixes. Times are process CPU
seconds (see ``timed``), so run it with the default ``--threads 1``.
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from eval.config import load_config
from vmn.model.synthetic import toy_frames
from vmn.model.vectormapnet import VectorMapNet
from vmn.tokens import EOS
from vmn.types import MapElement, VectorMap

ROOT = Path(__file__).resolve().parents[1]


def default_config(**generator):
    config = load_config(ROOT / "configs" / "default.toml").map_model
    config.generator = dataclasses.replace(config.generator, **generator)
    return config


def busy_frames(n: int, lines: int, vertices: int, seed: int):
    """Toy sensor data with ``lines`` random smooth polylines of ``vertices`` vertices as the GT map."""
    rng = np.random.default_rng(seed)
    frames = toy_frames(n, seed=seed)
    for frame in frames:
        elements = []
        for i in range(lines):
            start = rng.uniform([-25, -12], [25, 12])
            steps = np.cumsum(rng.normal(0, 0.3, (vertices, 2)) + [0.4, 0.0], axis=0)
            points = np.clip(start + steps, [-29.9, -14.9], [29.9, 14.9])
            elements.append(MapElement(("divider", "boundary", "ped_crossing")[i % 3], points))
        frame.gt_map = VectorMap(frame.frame_id, elements)
    return frames


def timed(fn, repeats: int) -> float:
    """Median CPU time of the process (not wall time: on a shared machine wall time mostly measures
    the neighbours; with one torch thread, CPU time is what the work costs)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return statistics.median(times)


def training_step_time(memory: str, frames, repeats: int, seed: int) -> float:
    torch.manual_seed(seed)
    config = default_config(memory=memory, sampling="none", max_vertices=30)
    config.detector = dataclasses.replace(config.detector, num_queries=100)
    model = VectorMapNet(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = model.encoder(frames)

    def step():
        loss, _ = model(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return timed(step, repeats)


def force_length(generator, vertices: int) -> None:
    """Lines end exactly after ``vertices`` vertices (a benchmark with random weights needs fixed lengths)."""
    eos_step = 2 * vertices
    generator.allowed[:, EOS] = False
    generator.allowed[eos_step] = False
    generator.allowed[eos_step, EOS] = True


def decoding(seed: int, repeats: int, lines: int = 35, vertices: int = 64):
    torch.manual_seed(seed)
    model = VectorMapNet(default_config(max_vertices=vertices)).eval()
    generator = model.generator
    force_length(generator, vertices)
    bev = torch.randn(1, 128, 25, 50)
    args = (bev, torch.zeros(lines, dtype=torch.int64), torch.randint(0, 3, (lines,)), torch.rand(lines, 2, 2))
    cached = generator.generate(*args, use_cache=True)[0]
    plain = generator.generate(*args, use_cache=False)[0]
    same = bool(torch.equal(cached, plain))
    t_cached = timed(lambda: generator.generate(*args, use_cache=True), repeats)
    t_plain = timed(lambda: generator.generate(*args, use_cache=False), max(1, repeats // 2))
    return t_cached, t_plain, same


def inference_breakdown(seed: int, repeats: int, lines: int = 35, vertices: int = 20):
    torch.manual_seed(seed)
    config = default_config()
    config.detector = dataclasses.replace(config.detector, score_threshold=0.0, max_elements=lines)
    model = VectorMapNet(config).eval()
    force_length(model.generator, vertices)
    frame = toy_frames(1, seed=seed)[0]
    out = {}
    with torch.no_grad():
        out["encode frame"] = timed(lambda: model.encoder([frame]), repeats)
        batch = model.encoder([frame])
        bev = model.bev
        out["camera branch"] = timed(lambda: bev.camera(batch.images, batch.intrinsics, batch.cam_to_ego), repeats)
        out["lidar branch"] = timed(lambda: bev.lidar(batch.points, batch.point_batch, 1), repeats)
        levels = bev(batch)
        out["bev (all, incl. fusion)"] = timed(lambda: bev(batch), repeats)
        out["detector"] = timed(lambda: model.detector(levels), repeats)
        out["total predict(frame)"] = timed(lambda: model.predict_batch(model.encoder([frame])), repeats)
    out["generator (rest)"] = out["total predict(frame)"] - out["bev (all, incl. fusion)"] - out["detector"] \
        - out["encode frame"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: steadiest on a shared machine)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {platform.machine()}; times are CPU seconds")

    frames = busy_frames(4, 24, 30, args.seed)
    box = training_step_time("box", frames, args.repeats, args.seed)
    full = training_step_time("full", frames, args.repeats, args.seed)
    print(f"training step, batch 4 x 24 polylines x 61 tokens, 100 queries (median of {args.repeats}):")
    print(f"  generator memory 'full' (25 x 50 BEV): {full:6.2f} s")
    print(f"  generator memory 'box'  (8 x 8 / line): {box:6.2f} s   -> {full / box:.1f}x faster")

    t_cached, t_plain, same = decoding(args.seed, args.repeats)
    print("greedy decoding, 35 polylines x 64 vertices (129 steps):")
    print(f"  without cache: {t_plain:6.2f} s")
    print(f"  with cache:    {t_cached:6.2f} s   -> {t_plain / t_cached:.1f}x faster; same tokens: {same}")

    for lines, vertices in ((15, 8), (35, 20)):
        print(f"inference of one frame (2 cameras, fusion), {lines} lines x {vertices} vertices:")
        for stage, seconds in inference_breakdown(args.seed, args.repeats, lines, vertices).items():
            print(f"  {stage:28s} {1000 * seconds:7.1f} ms")


if __name__ == "__main__":
    main()
