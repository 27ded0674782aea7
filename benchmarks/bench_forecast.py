"""Forecaster batch-inference throughput (agents/s) on CPU, beside the CV baseline in the same run.

    .venv/bin/python benchmarks/bench_forecast.py [--checkpoint RUN/model.pt] [--threads 2] [--data data/default]
                                                  [--reference]

Without a checkpoint it times an untrained model of the default preset (speed
does not depend on the weights). The samples are those of ``--data``'s test split
(ground-truth maps as the forecaster reads them, ``forecaster_source``, for a map model),
or of small synthetic scenes without it. Timed: collating the samples (map encoding
included) and the forward pass with mode selection, and collation on its own; not timed:
sample extraction, which
is where a forecaster that derives lane centres derives them (their cost per frame is
printed on its own line).

``--reference`` also times the inference of before the fast paths, in the same process and
first, before anything else ran: the parts of the batch one after the other at ``--threads``
threads, ``select_modes`` over the full forward pass, the allocator left as it was
(today's collation), and checks that the numbers are the same to the bit.
Timings are the median (and best) of ``--repeats``, with the load average beside them: on
a shared machine wall time follows the other jobs, CPU time less so.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from forecasting.baselines import constant_velocity
from forecasting.frames_io import load_split
from forecasting.inference import ForecastModel, load_model
from forecasting.map_sources import NoMap, forecaster_source, forecaster_view
from forecasting.model import ForecastModelConfig, build
from forecasting.rts import select_modes
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.synthetic import make_frames
from forecasting.train import INFERENCE_BATCH, collate_for
from vmn.lanes import with_lane_centres
from vmn.protocol import PROTOCOLS, keep_classes


@torch.inference_mode()
def reference_predict(model: ForecastModel, samples, batch_size: int):
    """``ForecastModel.predict_samples`` as it was before the fast paths (predict_batch of 79de11e)."""
    net = model.model.eval()
    batch = collate_for(net, samples, model.data_config, with_future=False)
    trajs, probs = [], []
    for start in range(0, batch["history"].shape[0], batch_size):
        part = {key: value[start:start + batch_size] for key, value in batch.items()}
        t, p = select_modes(*net(part), net.config.num_modes)
        trajs.append(t.cpu().numpy())
        probs.append(p.cpu().numpy())
    return np.concatenate(trajs).astype(np.float64), np.concatenate(probs).astype(np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="model.pt of a training run (default: untrained default preset)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data", help="dataset root (what `vmnbench generate` wrote); its test split is timed")
    parser.add_argument("--scenes", type=int, default=30, help="synthetic scenes, without --data")
    parser.add_argument("--batch-size", type=int, default=INFERENCE_BATCH)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--reference", action="store_true",
                        help="also time the inference of before the fast paths, and compare the numbers")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.checkpoint:
        model = load_model(args.checkpoint)
    else:
        data_config = ForecastDataConfig()
        model = ForecastModel(build(ForecastModelConfig(), data_config.history_steps, data_config.future_steps,
                                    use_map=True), data_config, "gt")
    config = model.model.config
    source = forecaster_source(config, "gt") if model.uses_map else NoMap()
    frames = load_split(args.data, "test") if args.data else make_frames(args.scenes, 0)
    samples = extract_samples(frames, source, model.data_config)

    def timed(fn) -> tuple[list[float], list[float]]:
        """Wall and CPU seconds of each repeat (CPU time resists other jobs on a shared machine)."""
        wall, cpu = [], []
        for _ in range(args.repeats):
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            fn()
            wall.append(time.perf_counter() - start_wall)
            cpu.append(time.process_time() - start_cpu)
        return wall, cpu

    n = len(samples)

    def report(name: str, wall: list[float], cpu: list[float]) -> None:
        print(f"{name:12s} {n / statistics.median(wall):8.0f} agents/s wall (median {statistics.median(wall):.2f} s, "
              f"best {min(wall):.2f} s), {n / statistics.median(cpu):8.0f} agents per CPU-second "
              f"(median {statistics.median(cpu):.2f} s)")

    load_before = os.getloadavg()
    if args.reference:
        reference_predict(model, samples[:64], args.batch_size)  # warm-up
        reference_wall, reference_cpu = timed(lambda: reference_predict(model, samples, args.batch_size))
        expected = reference_predict(model, samples, args.batch_size)
    model.predict_samples(samples[:64])  # warm-up
    model_wall, model_cpu = timed(lambda: model.predict_samples(samples, args.batch_size))
    collate_wall, collate_cpu = timed(lambda: collate_for(model.model, samples, model.data_config, with_future=False))
    cv_wall, cv_cpu = timed(lambda: constant_velocity(samples, config.num_modes, model.data_config.dt))
    load_after = os.getloadavg()

    print(f"{n} agents, {args.threads} threads, batch {args.batch_size}, map source {model.map_source}, "
          f"{args.repeats} repeats, load average {load_before[0]:.1f} before, {load_after[0]:.1f} after "
          f"({os.cpu_count()} CPUs)")
    if args.reference:
        report("reference:", reference_wall, reference_cpu)
    report("forecaster:", model_wall, model_cpu)
    report("  collation:", collate_wall, collate_cpu)
    report("CV baseline:", cv_wall, cv_cpu)
    print(f"forecaster / CV CPU-time ratio: {statistics.median(model_cpu) / statistics.median(cv_cpu):.1f}x")
    if args.reference:
        trajs, probs = model.predict_samples(samples, args.batch_size)
        same = np.array_equal(trajs, expected[0]) and np.array_equal(probs, expected[1])
        print(f"reference / forecaster: {statistics.median(reference_wall) / statistics.median(model_wall):.2f}x wall, "
              f"{statistics.median(reference_cpu) / statistics.median(model_cpu):.2f}x CPU time; "
              f"numbers bit-identical: {same}")
    if model.uses_map:
        maps = [frame.gt_map for frame in frames]
        start = time.perf_counter()
        for vector_map in maps:
            forecaster_view(vector_map, config)
        view = (time.perf_counter() - start) / len(maps)
        paper = [keep_classes(vector_map, PROTOCOLS["paper"]) for vector_map in maps]
        start = time.perf_counter()
        for vector_map in paper:
            with_lane_centres(vector_map)
        lanes = (time.perf_counter() - start) / len(maps)
        print(f"map per frame (not timed above; in sample extraction): forecaster_view {1000 * view:.2f} ms "
              f"(lane_centres {config.lane_centres!r}); lane centres derived from the paper classes: "
              f"{1000 * lanes:.2f} ms")


if __name__ == "__main__":
    main()
