"""Forecaster batch-inference throughput (agents/s) on CPU, beside the CV baseline in the same run.

    .venv/bin/python benchmarks/bench_forecast.py [--checkpoint RUN/model.pt] [--threads 2] [--data data/default]

Without a checkpoint it times an untrained model of the default preset (speed
does not depend on the weights). The samples are those of ``--data``'s test split
(ground-truth maps for a map model), or of small synthetic scenes without it. Timed:
collating the samples (map encoding included) and the forward pass with mode
selection; not timed: sample extraction.
"""
from __future__ import annotations

import argparse
import time

import torch

from forecasting.baselines import constant_velocity
from forecasting.frames_io import load_split
from forecasting.inference import ForecastModel, load_model
from forecasting.map_sources import GroundTruthMap, NoMap
from forecasting.model import ForecastModelConfig, build
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.synthetic import make_frames
from forecasting.train import INFERENCE_BATCH


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="model.pt of a training run (default: untrained default preset)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data", help="dataset root (what `vmnbench generate` wrote); its test split is timed")
    parser.add_argument("--scenes", type=int, default=30, help="synthetic scenes, without --data")
    parser.add_argument("--batch-size", type=int, default=INFERENCE_BATCH)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.checkpoint:
        model = load_model(args.checkpoint)
    else:
        data_config = ForecastDataConfig()
        model = ForecastModel(build(ForecastModelConfig(), data_config.history_steps, data_config.future_steps,
                                    use_map=True), data_config, "gt")
    source = GroundTruthMap() if model.uses_map else NoMap()
    frames = load_split(args.data, "test") if args.data else make_frames(args.scenes, 0)
    samples = extract_samples(frames, source, model.data_config)
    model.predict_samples(samples[:64])  # warm-up

    def best_time(fn) -> tuple[float, float]:
        """Best wall and CPU seconds over the repeats (CPU time resists other jobs on a shared machine)."""
        wall, cpu = [], []
        for _ in range(args.repeats):
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            fn()
            wall.append(time.perf_counter() - start_wall)
            cpu.append(time.process_time() - start_cpu)
        return min(wall), min(cpu)

    n = len(samples)
    model_wall, model_cpu = best_time(lambda: model.predict_samples(samples, args.batch_size))
    cv_wall, cv_cpu = best_time(lambda: constant_velocity(samples, model.model.config.num_modes,
                                                          model.data_config.dt))
    print(f"{n} agents, {args.threads} threads, batch {args.batch_size}, map source {model.map_source}")
    print(f"forecaster:  {n / model_wall:8.0f} agents/s wall ({model_wall:.2f} s), "
          f"{n / model_cpu:8.0f} agents per CPU-second ({model_cpu:.2f} s)")
    print(f"CV baseline: {n / cv_wall:8.0f} agents/s wall ({cv_wall:.2f} s), "
          f"{n / cv_cpu:8.0f} agents per CPU-second ({cv_cpu:.2f} s)")
    print(f"forecaster / CV CPU-time ratio: {model_cpu / cv_cpu:.1f}x")


if __name__ == "__main__":
    main()
