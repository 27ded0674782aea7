"""Inference: ``load_model(path).predict(histories, vector_map)``, and the forecast file.

Closed-loop use::

    model = forecasting.load_model("runs/fc-gt/model.pt")
    forecasts = model.predict(tracks, ego_map, ego_pose)   # one Forecast per track

``tracks`` are world-frame ``AgentTrack``s up to now; each is forecast from its
last observed step, the others serve as its neighbours. ``ego_map`` is the ego's
map in its ego frame (``None`` for a model trained without a map; ignored by such
a model), cut to the model's class set and given its derived lane centres as the
model was trained (``forecasting.map_sources.forecaster_view``), ``ego_pose`` the 4 x 4 world <- ego pose. Forecast trajectories are in
the world frame, with absolute timestamps.

Forecast file (JSON Lines, one agent a line, world frame, metres, seconds)::

    {"schema_version": 1, "frame_id": "scene-0003/000012", "track_id": "veh-4",
     "timestamps": [T], "trajectories": [K][T][2], "probabilities": [K]}
"""
from __future__ import annotations

import json
import os
from typing import Iterable, Sequence

import numpy as np

from forecasting import checkpoint
from forecasting.map_sources import forecaster_view
from forecasting.model import ForecastModelConfig, Forecaster, build
from forecasting.samples import ForecastDataConfig, ForecastSample, build_sample
from forecasting.train import INFERENCE_BATCH, collate_for, predict_batch
from forecasting.transforms import apply, se2_from_pose
from vmn.config import from_dict
from vmn.io import atomic_output, read_json_lines
from vmn.types import AgentTrack, Forecast, VectorMap

FORECAST_SCHEMA_VERSION = 1


class ForecastModel:
    """A trained forecaster with its sample settings; see the module docstring."""

    def __init__(self, model: Forecaster, data_config: ForecastDataConfig, map_source: str,
                 bev_weights: str | None = None):
        self.model = model.eval()
        self.data_config = data_config
        self.map_source = map_source
        self.bev_weights = bev_weights   # the BEV extractor whose features it reads, or None

    @property
    def uses_bev(self) -> bool:
        return self.model.use_bev

    def check_bev(self, fingerprint: str | None) -> None:
        """Refuse BEV features of another extractor than the one this forecaster learnt on."""
        if self.uses_bev and fingerprint != self.bev_weights:
            raise ValueError(f"this forecaster (map source {self.map_source!r}) learnt on the BEV features of "
                             f"another map model's extractor; give it the features of that model, or retrain it")

    @property
    def uses_map(self) -> bool:
        return self.model.use_map

    def predict_samples(self, samples: Sequence[ForecastSample], batch_size: int = INFERENCE_BATCH):
        """Agent-frame forecasts of prepared samples: ([M, K, F, 2], probabilities [M, K])."""
        batch = collate_for(self.model, samples, self.data_config, with_future=False)
        return predict_batch(self.model, batch, batch_size)

    def predict(self, histories: Sequence[AgentTrack], vector_map: VectorMap | None = None,
                ego_pose: np.ndarray | None = None, batch_size: int = INFERENCE_BATCH) -> list[Forecast]:
        if not histories:
            return []
        if self.uses_bev:
            raise ValueError(f"this forecaster (map source {self.map_source!r}) reads the mapper's BEV features, "
                             f"which live forecasting (the closed loop) does not give; use a vector-map forecaster")
        if self.uses_map and vector_map is None:
            raise ValueError(f"this forecaster was trained with map source {self.map_source!r}: give it a map")
        world_from_ego = se2_from_pose(np.eye(4) if ego_pose is None else ego_pose)
        ego_map = forecaster_view(vector_map, self.model.config) if self.uses_map else None
        samples = []
        for track in histories:
            observed = np.flatnonzero(track.valid)
            if len(observed) == 0:
                raise ValueError(f"track {track.track_id!r}: no observed step to forecast from")
            now = float(track.timestamps[observed[-1]])
            others = [t for t in histories if t is not track]
            sample = build_sample(track, others, now, "predict", ego_map, world_from_ego, self.data_config,
                                  need_future=False)
            if sample is None:
                raise ValueError(f"track {track.track_id!r}: needs at least {self.data_config.min_history_steps} "
                                 f"observed steps in the last {self.data_config.history_steps}")
            samples.append(sample)
        trajs, probs = self.predict_samples(samples, batch_size)
        return [Forecast(apply(s.world_from_agent, t), p, s.future_timestamps)
                for s, t, p in zip(samples, trajs, probs)]


def load_model(path: str | os.PathLike) -> ForecastModel:
    """A ``ForecastModel`` from ``model.pt`` (or ``checkpoint.pt``) of a training run."""
    payload = checkpoint.load(path)
    meta = payload["meta"]
    try:
        model_config = from_dict(ForecastModelConfig, meta["model_config"], "forecast_model")
        data_config = from_dict(ForecastDataConfig, meta["data_config"], "forecast_data")
        model = build(model_config, meta["history_steps"], meta["future_steps"], meta["use_map"],
                      meta.get("use_bev", False))
        model.load_state_dict(payload["model"])
    except (KeyError, RuntimeError, ValueError) as err:
        raise checkpoint.CheckpointError(f"{path}: checkpoint does not match the model ({err})") from None
    return ForecastModel(model, data_config, meta["map_source"], meta.get("bev_weights"))


def forecast_records(samples: Sequence[ForecastSample], trajs: np.ndarray, probs: np.ndarray) -> list[dict]:
    """Forecast-file lines for agent-frame predictions of ``samples`` (moved to the world frame)."""
    return [{"schema_version": FORECAST_SCHEMA_VERSION, "frame_id": s.frame_id, "track_id": s.track_id,
             "timestamps": s.future_timestamps.tolist(), "trajectories": apply(s.world_from_agent, t).tolist(),
             "probabilities": p.tolist()} for s, t, p in zip(samples, trajs, probs)]


def write_forecasts(path: str | os.PathLike, records: Iterable[dict]) -> None:
    """Write atomically (temporary file, then rename)."""
    with atomic_output(path) as handle:
        for record in records:
            handle.write(json.dumps(record, allow_nan=False) + "\n")


def read_forecasts(path: str | os.PathLike) -> list[tuple[str, str, Forecast]]:
    """-> [(frame_id, track_id, Forecast)]; errors name the file and line."""

    def parse(data: dict) -> tuple[str, str, Forecast]:
        if data.get("schema_version") != FORECAST_SCHEMA_VERSION:
            raise ValueError(f"schema_version: expected {FORECAST_SCHEMA_VERSION}")
        forecast = Forecast(data["trajectories"], data["probabilities"], data["timestamps"])
        return data["frame_id"], data["track_id"], forecast

    return read_json_lines(path, parse)
