"""``benchmark.workers``: the stages of ``vmnbench run`` that share their work out over processes,
timed with 1 worker (the baseline) and with N, in the same run, on the same inputs.

    .venv/bin/python benchmarks/bench_workers.py [--workers 2] [--frames 120] [--settings 6] [--data DIR]
        [--forecast-epochs 40] [--only prediction|sweep|forecasters]

- map prediction: ``predict_frames`` on ``--frames`` toy frames (VectorMapNet, the default
  config's size, random weights), the baseline with torch's own choice of threads, as
  ``vmnbench run`` predicted before. How long decoding runs depends on the weights (toy frames
  take about 60 ms each here, real ones 150-190 ms with the shipped model), so the ratio is the
  result, not the seconds;
- the sensitivity sweep: ``--settings`` perturbed-map settings, each scoring the map AP of the
  perturbed maps of ``--frames`` test frames and the shipped ground-truth-map forecaster on
  their samples. The frames are ``--data``'s test split (e.g. the default dataset that
  ``vmnbench run`` generates), else those of the quick preset with 12 test scenes, generated
  into a temporary folder.

- forecaster training: the ``train-forecast-<source>`` stages of a quick-preset run
  (``eval/forecaster_stages.py``) with ``--forecast-epochs`` epochs and 8 extra sensor-free
  scenes: the no-map and GT-map models one after the other, then side by side in ``--workers``
  processes; the predicted-map one after them either way. Timed from the first stage's start to
  the last one's end, read off the run's log; the model files must be the same bytes.

The first two pairs start after a warm-up call, so that neither pays for the first imports; the
third reuses a run whose data, map model and predicted maps are already made.

Wall-clock seconds; the ratio only means something on an otherwise idle machine with at
least ``--workers`` cores. Each pair of runs must also give the same results, which is checked.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def timed(function):
    started = time.perf_counter()
    result = function()
    return time.perf_counter() - started, result


def bench_prediction(frame_count: int, workers: int) -> tuple[float, float]:
    from eval.config import load_config
    from vmn.model.predict import predict_frames
    from vmn.model.synthetic import toy_frames
    from vmn.model.vectormapnet import VectorMapNet

    torch.manual_seed(0)
    model = VectorMapNet(load_config(ROOT / "configs" / "default.toml").map_model).eval()
    frames = toy_frames(frame_count, seed=0)
    predict_frames(model, frames[:2])   # warm-up
    alone, maps_alone = timed(lambda: predict_frames(model, frames))
    shared, maps_shared = timed(lambda: predict_frames(model, frames, workers=workers))
    same = [[(e.label, e.points.round(3).tolist()) for e in m.elements] for m in maps_alone] == \
        [[(e.label, e.points.round(3).tolist()) for e in m.elements] for m in maps_shared]
    print(f"predict_frames, {frame_count} frames: {alone:.1f} s with 1 process ({torch.get_num_threads()} "
          f"threads), {shared:.1f} s with {workers} (1 thread each): {alone / shared:.2f}x"
          f"{'' if same else '  (maps differ beyond 1 mm!)'}")
    return alone, shared


def bench_sweep(frame_count: int, setting_count: int, workers: int, data: Path | None) -> tuple[float, float]:
    import tempfile

    from eval.run_config import RunConfig
    from eval.run_context import RunContext
    from eval.sensitivity import sensitivity_sweep
    from eval.stages import Stages
    from forecasting.frames_io import load_split
    from forecasting.inference import load_model
    from forecasting.map_sources import build_map_source
    from forecasting.samples import extract_samples
    from sim.dataset import generate_dataset, quick_config

    if data is None:
        config = quick_config()
        config["data"]["test_scenes"] = 12
        with tempfile.TemporaryDirectory() as scratch:
            generate_dataset(config, Path(scratch), seed=0, workers=workers, splits=("test",))
            frames = load_split(Path(scratch), "test")[:frame_count]
    else:
        frames = load_split(data, "test")[:frame_count]
    model = load_model(ROOT / "checkpoints" / "default" / "forecast-gt.pt")
    samples = extract_samples(frames, build_map_source("none"), model.data_config)
    gt = [f.gt_map for f in frames]
    families = ("vertex_jitter", "lateral_shift", "dropout", "false_positive", "class_flip", "truncation")
    run_config = RunConfig({"benchmark": {"perturbations": list(families[:setting_count]), "strengths": [0.5]},
                            "forecast_data": dataclasses.asdict(model.data_config)})
    unused = Path(tempfile.gettempdir())   # the sweep writes no file and runs no stage
    run = RunContext(run_config, model.model.config.map_classes, 0, unused, Stages(unused), log=lambda line: None)
    first = {f.frame_id for f in frames[:2]}
    warm_up = dataclasses.replace(run, config=run_config.with_table("benchmark", perturbations=list(families[:1])))
    sensitivity_sweep(warm_up, model, frames[:2], [s for s in samples if s.frame_id in first], gt[:2])
    alone, one = timed(lambda: sensitivity_sweep(run, model, frames, samples, gt))
    fanned_out = dataclasses.replace(run, config=run_config.with_table("benchmark", workers=workers))
    shared, many = timed(lambda: sensitivity_sweep(fanned_out, model, frames, samples, gt))
    close = np.allclose([p["minFDE"] for c in one["curves"].values() for p in c],
                        [p["minFDE"] for c in many["curves"].values() for p in c], atol=1e-5)
    print(f"sensitivity sweep, {setting_count} settings x {len(frames)} frames ({len(samples)} samples): "
          f"{alone:.1f} s with 1 process, {shared:.1f} s with {workers}: {alone / shared:.2f}x"
          f"{'' if close else '  (results differ!)'}")
    return alone, shared


def bench_forecaster_training(workers: int, epochs: int) -> tuple[float, float]:
    import shutil
    import tempfile

    from eval.benchmark import run_benchmark
    from eval.config import load_config

    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        config = load_config(ROOT / "configs" / "quick.toml", [
            f"benchmark.data_root='{root / 'data'}'", f"benchmark.checkpoints='{root / 'none'}'",
            "benchmark.closed_loop_episodes=0", "benchmark.forecast_extra_scenes=8",
            f"forecast_train.epochs={epochs}"])
        run_benchmark(config, root / "made", log=lambda line: None)   # data, map model, maps, extra scenes
        seconds, models = {}, {}
        for count in (1, workers):
            run = root / f"workers-{count}"
            shutil.copytree(root / "made", run)
            for source in ("none", "gt", "pred"):
                shutil.rmtree(run / f"forecast-{source}")
                (run / "stages" / f"train-forecast-{source}.json").unlink()
            log = root / f"log-{count}.txt"

            def stamp(line: str, log=log) -> None:   # from forked workers too: one append each
                with log.open("a") as handle:
                    handle.write(f"{time.perf_counter()} {line}\n")

            run_benchmark(config.with_table("benchmark", workers=count), run, log=stamp)
            times = [float(line.split(" ", 1)[0]) for line in log.read_text().splitlines()
                     if "[train-forecast-" in line]
            seconds[count] = max(times) - min(times)
            models[count] = [(run / f"forecast-{s}" / "model.pt").read_bytes() for s in ("none", "gt", "pred")]
    alone, shared = seconds[1], seconds[workers]
    print(f"forecaster training, quick preset, {epochs} epochs, 8 extra scenes: {alone:.1f} s with 1 process, "
          f"{shared:.1f} s with {workers}: {alone / shared:.2f}x"
          f"{'' if models[1] == models[workers] else '  (model files differ!)'}")
    return alone, shared


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--settings", type=int, default=6)
    parser.add_argument("--data", type=Path, default=None, help="a generated dataset (default: quick, generated)")
    parser.add_argument("--forecast-epochs", type=int, default=40)
    parser.add_argument("--only", choices=("prediction", "sweep", "forecasters"), help="run one of the three")
    args = parser.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}")
    if args.only in (None, "prediction"):
        bench_prediction(args.frames, args.workers)
    if args.only in (None, "sweep"):
        bench_sweep(args.frames, args.settings, args.workers, args.data)
    if args.only in (None, "forecasters"):
        bench_forecaster_training(args.workers, args.forecast_epochs)


if __name__ == "__main__":
    main()
