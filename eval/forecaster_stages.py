"""The ``train-forecast-<source>`` stages of ``vmnbench run``: one forecaster per map setting.

Each setting's model is the shipped one when its card matches the run (``eval/provenance.py``),
the one an earlier run of the same key left in ``<run>/forecast-<source>/``, or trained now.
The settings that begin from nothing (no map, the ground-truth map) train side by side, one
forked process each up to ``benchmark.workers``; then the ones warm-started from them (the
predicted-map settings begin from the GT-map model). Every model trains on its own
``forecast_train.num_threads`` and its own seed wherever it runs, so the files are the same
bytes as one after the other; on 2 cores a run that trains the no-map and GT-map models takes
as long as the slower of the two.
"""
from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from eval.benchmark_config import pred_forecast_setup
from eval.provenance import shipped_forecaster
from eval.run_config import RunConfig
from eval.run_context import RunContext
from forecasting.bev_tokens import with_bev
from forecasting.map_sources import PREDICTED_SOURCES, forecaster_source, reads_bev
from forecasting.samples import extract_samples, extract_training_samples
from forecasting.train import train as train_forecaster
from vmn.io import file_hash
from vmn.model.bev_features import BevFeatures
from vmn.parallel import imap, use_executor

# The forecaster each warm-started setting begins from ([forecast_pred] init = "gt"): its twin
# without what it adds, the predicted-map ones from the GT-map model, bev from the no-map one.
WARM_START_FROM = {"pred": "gt", "pred-noscore": "gt", "pred+bev": "gt", "bev": "none"}


@dataclass(frozen=True)
class ForecasterInputs:
    """What every forecaster stage of a run reads. ``extra_frames`` returns the sensor-free
    scenes of ``benchmark.forecast_extra_scenes`` (generating them the first time)."""

    run: RunContext
    frames: dict                          # split -> the run's frames
    pred_paths: dict                      # split (and "bev-<split>") -> predicted maps / BEV features
    map_pt: Path | None                   # the run's VectorMapNet; None with --pred-maps
    extra_frames: Callable[[], list]


@dataclass(frozen=True)
class _Training:
    """A stage's work: train one forecaster into ``out_dir`` (resuming from its checkpoint)."""

    inputs: ForecasterInputs
    source: str
    config: RunConfig                     # what the model trains with ([forecast_pred] applied)
    init_from: Path | None
    features: dict                        # split -> BevFeatures, for the BEV settings
    uses_extra: bool
    out_dir: Path

    def __call__(self) -> None:
        model_config, run, pred_paths = self.config.forecast_model, self.inputs.run, self.inputs.pred_paths
        predicted = self.source in PREDICTED_SOURCES
        map_source = forecaster_source(model_config, self.source, pred_maps=pred_paths["train"] if predicted else None)
        val_source = forecaster_source(model_config, self.source, pred_maps=pred_paths["val"] if predicted else None)
        train_frames = self.inputs.frames["train"]
        if self.uses_extra:
            train_frames = train_frames + self.inputs.extra_frames()
        train_samples = extract_training_samples(train_frames, map_source, run.forecast_data)
        val_samples = extract_samples(self.inputs.frames["val"], val_source, run.forecast_data)
        if self.features:
            train_samples = with_bev(train_samples, self.features["train"], model_config.bev_points)
            val_samples = with_bev(val_samples, self.features["val"], model_config.bev_points)
        train_forecaster(train_samples, val_samples, model_config, self.config.forecast_train,
                         run.forecast_data, self.out_dir, self.source, seed=run.seed, resume=True,
                         init_from=self.init_from, device=run.bench.torch_device,
                         bev_weights=self.features["train"].fingerprint if self.features else None)


@dataclass(frozen=True)
class _Stage:
    """One setting's training stage, ready to run (or to be skipped by its key)."""

    name: str
    key: dict
    training: _Training                   # the stage's work

    @property
    def model(self) -> Path:
        return self.training.out_dir / "model.pt"


def forecaster_checkpoints(inputs: ForecasterInputs) -> dict[str, Path]:
    """Every setting's forecaster checkpoint, in ``benchmark.forecast_settings`` order."""
    settings = inputs.run.bench.forecast_settings
    independent = [s for s in settings if WARM_START_FROM.get(s) not in settings]
    paths: dict[str, Path] = {}
    for wave in (independent, [s for s in settings if s not in independent]):
        paths.update(_train_wave(inputs, wave, paths))
    return {source: paths[source] for source in settings}


def _train_wave(inputs: ForecasterInputs, sources: list[str], trained: dict[str, Path]) -> dict[str, Path]:
    """The checkpoints of ``sources``, none of which begins from another of them."""
    run = inputs.run
    paths, pending = {}, []
    for source in sources:
        shipped = shipped_forecaster(source, run.config, run.stages, inputs.map_pt)
        if shipped is not None:
            paths[source] = shipped
            continue
        stage = _stage(inputs, source, trained.get(WARM_START_FROM.get(source)))
        paths[source] = stage.model
        pending.append(stage)
    to_train = [s for s in pending if not run.stages.done(s.name, s.key, [s.model])]
    if any(s.training.uses_extra for s in to_train):
        inputs.extra_frames()   # here, once: the forked trainings inherit the scenes
    workers = min(run.bench.workers, len(to_train)) if run.bench.torch_device.type == "cpu" else 1
    by_name = {s.name: s for s in pending}
    # Forked processes share the frames without pickling them, so this fan-out stays local
    # even on the Ray executor.
    with use_executor("local"):
        for timings, skipped in imap(_run_stage, by_name, [s.name for s in pending], workers):
            run.stages.timings.update(timings)
            run.stages.skipped.extend(name for name in skipped if name not in run.stages.skipped)
    return paths


def _run_stage(stages: dict[str, _Stage], name: str) -> tuple[dict, list]:
    """Run (or skip) one stage; return the timings and skipped names of this process's stages,
    which a forked worker cannot hand back any other way."""
    if multiprocessing.parent_process() is not None:   # a forked worker: its log lines as they come
        sys.stdout.reconfigure(line_buffering=True)
    stage = stages[name]
    run_stages = stage.training.inputs.run.stages
    run_stages.run(stage.name, stage.key, [stage.model], stage.training, work_dir=stage.model.parent)
    return dict(run_stages.timings), list(run_stages.skipped)


def _stage(inputs: ForecasterInputs, source: str, warm_model: Path | None) -> _Stage:
    """``source``'s training stage: its config (``pred`` and the BEV settings as ``[forecast_pred]``
    says: from scratch or from ``warm_model``, the ``WARM_START_FROM`` forecaster) and its key."""
    run = inputs.run
    config, init_from = run.config, None
    predicted, bev = source in PREDICTED_SOURCES, reads_bev(source)
    if predicted or bev:
        config, init = pred_forecast_setup(config)
        init_from = warm_model if init == "gt" else None
    features = {split: BevFeatures(inputs.pred_paths[f"bev-{split}"]) for split in ("train", "val")} if bev else {}
    if bev:   # the attention reads as many channels as the run's map model writes
        channels = features["train"].shape[0]
        config = config.with_tables(forecast_model={**config.table("forecast_model"), "bev_channels": channels})
    tables = {name: config.table(name) for name in ("forecast_model", "forecast_train", "forecast_data")}
    key = {**tables, "source": source, "data": run.data_hash, "seed": run.seed,
           "pred": file_hash(inputs.pred_paths["train"]) if predicted else None}
    if init_from is not None:   # a model that begins from nothing keeps the key it had before warm starts
        key["init_from"] = file_hash(init_from)
    if bev:
        key["bev_weights"] = features["train"].fingerprint
    extra = run.bench.extra_scenes(run.seed) if not (predicted or bev) else None
    if extra is not None:       # without extra scenes a model keeps the key it had before them
        key["extra_scenes"] = extra
    out_dir = run.out_dir / f"forecast-{source}"
    training = _Training(inputs, source, config, init_from, features, uses_extra=extra is not None, out_dir=out_dir)
    return _Stage(f"train-forecast-{source}", key, training)
