"""Shipped checkpoints and their cards: what a card records about how its model was made, and
when ``vmnbench run`` may use a shipped model instead of training its own.

A card (``<model>.json`` beside ``map.pt`` / ``forecast-<source>.pt``, written by
``scripts/ship_checkpoints.py``) records the config tables the model was trained with
(``model_tables``), and for forecasters the model a warm start began from and, for the
predicted-map one, the map model and inference settings whose maps it learnt on. A run uses a
shipped model only when all of these are the run's own (``shipped_map``, ``shipped_forecaster``).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from eval.benchmark_config import pred_forecast_setup
from eval.run_config import RunConfig
from forecasting.map_sources import PREDICTED_SOURCES
from vmn.config import ConfigError
from vmn.io import file_hash

#: The config tables that define a trained model, by the model.
MODEL_TABLES = {"map": ("map_model", "map_train"), "forecast": ("forecast_model", "forecast_train", "forecast_data")}


def model_tables(config: RunConfig, model: str) -> dict:
    """The config tables that define a trained model (``model`` = "map" or "forecast"), with
    every default filled in and in JSON's types (lists, not tuples), so that a card and a run
    compare equal however each spelt them."""
    tables = {name: dataclasses.asdict(getattr(config, name)) for name in MODEL_TABLES[model]}
    return json.loads(json.dumps(tables))


def card_matches(checkpoint: Path, config: RunConfig, model: str, source: str | None = None) -> bool:
    """Whether a shipped checkpoint's card records the same (resolved) config tables as this run.

    The card's tables are resolved like the run's: a field the card predates takes its default,
    which by this repository's rule keeps the behaviour models had before the field existed. A
    card naming a field the code no longer has matches nothing. A no-map forecaster (``source``
    "none") matches whatever the map aggregator's fields are, since it has no aggregator, and a
    forecaster without BEV attention whatever the BEV fields are (of the model and of training).
    """
    card = checkpoint.with_suffix(".json")
    if not card.is_file():
        return False
    try:
        recorded = model_tables(RunConfig(json.loads(card.read_text()).get("config", {})), model)
    except (ValueError, TypeError):
        return False
    tables = model_tables(config, model)
    if model == "map":   # inference settings are the run's to choose: load_model applies them
        from vmn.model.config import without_inference

        recorded = {**recorded, "map_model": without_inference(recorded.get("map_model", {}))}
        tables["map_model"] = without_inference(tables["map_model"])
    if model == "forecast":   # the fields of a branch the forecaster lacks say nothing about it
        from forecasting.map_sources import reads_bev
        from forecasting.model import BEV_BRANCH_FIELDS, MAP_BRANCH_FIELDS
        from forecasting.train import BEV_TRAIN_FIELDS

        unread = (MAP_BRANCH_FIELDS if source == "none" else ()) + (() if reads_bev(source) else BEV_BRANCH_FIELDS)
        unread_train = () if reads_bev(source) else BEV_TRAIN_FIELDS
        for fields in (recorded, tables):
            for name in unread:
                fields["forecast_model"].pop(name)
            for name in unread_train:
                fields["forecast_train"].pop(name)
    return all(recorded.get(name) == value for name, value in tables.items())


def run_map(config: RunConfig, stages) -> Path | None:
    """The map model a run uses without training one: ``benchmark.map_checkpoint`` (trained
    elsewhere; refused unless it has the run's [map_model] architecture, since the report
    describes that model), else the shipped one if its card matches, else None."""
    bench = config.benchmark
    if not bench.map_checkpoint:
        return shipped_map(config, stages)
    from vmn.model.checkpoint import load_model
    from vmn.model.config import without_inference

    given = Path(bench.map_checkpoint)
    if not given.is_file():
        raise FileNotFoundError(f"benchmark.map_checkpoint {given}: no such file")
    trained = json.loads(json.dumps(dataclasses.asdict(load_model(given).config)))
    wanted = json.loads(json.dumps(dataclasses.asdict(config.map_model)))
    trained, wanted = without_inference(trained), without_inference(wanted)
    if trained != wanted:
        section = next(name for name in wanted if trained.get(name) != wanted[name])
        raise ConfigError(f"benchmark.map_checkpoint {given}: trained with another [map_model] than this run's "
                          f"(first difference in {section!r}); run with the config it was trained with")
    return given


def shipped_map(config: RunConfig, stages) -> Path | None:
    """The shipped ``map.pt`` if its card records this run's map tables (and no ``--retrain``), else None."""
    shipped = Path(config.benchmark.checkpoints) / "map.pt"
    if shipped.is_file() and not stages.force and card_matches(shipped, config, "map"):
        return shipped
    return None


def shipped_forecaster(source: str, config: RunConfig, stages, map_pt: Path | None) -> Path | None:
    """The shipped ``forecast-<source>.pt`` if its card records this run's config tables (for
    ``pred`` and ``pred-noscore``, those of ``pred_forecast_setup``) and start, else None.

    The start: a ``pred`` model warm-started from a GT-map one (``[forecast_pred] init = "gt"``)
    is used only beside the very GT-map model it began from, shipped and used too; any other
    model only if it began from nothing. A ``pred`` model must also have learnt on the
    predictions of this run's map checkpoint (a new map model makes the old predicted-map
    forecaster stale), so none is shipped for another mapper's maps (``--pred-maps``).
    """
    from forecasting.map_sources import reads_bev

    if reads_bev(source):   # it learnt on one map model's BEV features: a run trains its own
        return None
    bench, init_hash = config.benchmark, None
    predicted = source in PREDICTED_SOURCES
    if predicted:
        if map_pt is None:   # --pred-maps: another mapper's maps, which no shipped model learnt on
            return None
        pred_config, init = pred_forecast_setup(config)
        if init == "gt":
            shipped_gt = shipped_forecaster("gt", config, stages, map_pt)
            if shipped_gt is None:   # this run trains its GT-map forecaster: pred must begin from that one
                return None
            init_hash = file_hash(shipped_gt)
        config = pred_config
    shipped = Path(bench.checkpoints) / f"forecast-{source}.pt"
    if not shipped.is_file() or stages.force or not card_matches(shipped, config, "forecast", source):
        return None
    card = json.loads(shipped.with_suffix(".json").read_text())
    if card.get("init_from") != init_hash:
        return None
    # The extra sensor-free training scenes (benchmark.forecast_extra_scenes) are part of what it
    # learnt from; shipped models are trained at seed 0, so their scenes are those of a seed-0 run.
    extra = card.get("extra_training_scenes") or {}
    if ({"scenes": extra.get("scenes"), "seed": extra.get("seed")} if extra else None) != \
            (bench.extra_scenes(0) if not predicted else None):
        return None
    if predicted and (card.get("map_checkpoint") != file_hash(map_pt)
                      or card.get("map_inference") != map_inference(config)):
        return None
    return shipped


def map_inference(config: RunConfig) -> dict:
    """The run's map inference settings (score threshold, decoding; plain JSON values): with the
    map checkpoint they decide the predicted maps a ``pred`` forecaster learnt on."""
    from vmn.model.config import inference_settings

    return inference_settings(config.map_model)
