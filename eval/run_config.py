"""A run's config, parsed once: the tables as written, and one typed section per table.

``eval/config.py`` reads the TOML (presets, ``[preset] base``, ``--set``) into nested dicts;
``RunConfig`` wraps them. Every command and stage reads its settings from a ``RunConfig``
section (``config.benchmark.workers``, ``config.forecast_model``) instead of parsing a table
itself, so a table is parsed by one dataclass in one place. A section is parsed the first time
it is read (a command that never reads ``[planner]`` does not import the closed loop), by the
function of the package that owns it; a wrong key or type is a ``ConfigError`` naming it.

``tables`` stays as written, since stage keys, cards and ``run.json`` record what the user set
(a default that changes later must not make every cached stage stale). A changed config is a
new ``RunConfig`` (``with_table``); sections never change in place.
"""
from __future__ import annotations

import copy
from functools import cached_property
from typing import TYPE_CHECKING, Any

from vmn.config import ConfigError, from_dict

if TYPE_CHECKING:   # the sections' types, imported when a section is first read
    from eval.benchmark_config import BenchmarkConfig, PredForecastConfig
    from eval.config import PresetConfig
    from forecasting.model import ForecastModelConfig
    from forecasting.samples import ForecastDataConfig
    from forecasting.train import ForecastTrainConfig
    from sim.closedloop.env import ClosedLoopConfig
    from sim.closedloop.planner import PlannerConfig
    from sim.config import DataConfig, SensorConfig
    from vmn.model.config import MapModelConfig, MapTrainConfig


class RunConfig:
    """The config of one command or benchmark run (see the module docstring)."""

    def __init__(self, tables: dict[str, Any] | None = None):
        self._tables = copy.deepcopy(dict(tables or {}))

    @property
    def tables(self) -> dict[str, Any]:
        """The tables as written, a copy (changing it changes nothing here)."""
        return copy.deepcopy(self._tables)

    def table(self, name: str) -> dict[str, Any]:
        """One table as written (empty when absent), a copy."""
        return copy.deepcopy(self._tables.get(name) or {})

    def with_table(self, name: str, **values) -> RunConfig:
        """A new config with ``values`` set in table ``name`` (the other keys kept)."""
        return RunConfig({**self._tables, name: {**self.table(name), **values}})

    def with_tables(self, **tables: dict) -> RunConfig:
        """A new config with whole tables replaced."""
        return RunConfig({**self._tables, **tables})

    def __eq__(self, other) -> bool:
        return isinstance(other, RunConfig) and other._tables == self._tables

    def __repr__(self) -> str:
        return f"RunConfig({self._tables!r})"

    @cached_property
    def data(self) -> DataConfig:
        from sim.config import data_config

        return data_config(self._tables)

    @cached_property
    def sensors(self) -> SensorConfig:
        from sim.config import sensor_config

        return sensor_config(self._tables)

    @cached_property
    def map_model(self) -> MapModelConfig:
        from vmn.model.config import model_config

        return model_config(self._tables.get("map_model"))

    @cached_property
    def map_train(self) -> MapTrainConfig:
        from vmn.model.config import train_config

        return train_config(self._tables.get("map_train"))

    @cached_property
    def map_inference(self) -> dict | None:
        """The map inference settings this config names (``vmn.model.config.inference_source``),
        None when it names none: a checkpoint keeps its own values for the rest."""
        from vmn.model.config import inference_source

        return inference_source(self._tables)

    @cached_property
    def forecast_data(self) -> ForecastDataConfig:
        from forecasting.samples import ForecastDataConfig

        return from_dict(ForecastDataConfig, self._tables.get("forecast_data"), "forecast_data")

    @cached_property
    def forecast_model(self) -> ForecastModelConfig:
        from forecasting.model import ForecastModelConfig

        return from_dict(ForecastModelConfig, self._tables.get("forecast_model"), "forecast_model")

    @cached_property
    def forecast_train(self) -> ForecastTrainConfig:
        from forecasting.train import ForecastTrainConfig

        return from_dict(ForecastTrainConfig, self._tables.get("forecast_train"), "forecast_train")

    @cached_property
    def forecast_pred(self) -> PredForecastConfig:
        from eval.benchmark_config import PredForecastConfig

        return from_dict(PredForecastConfig, self._tables.get("forecast_pred"), "forecast_pred")

    @cached_property
    def benchmark(self) -> BenchmarkConfig:
        from eval.benchmark_config import BenchmarkConfig

        return from_dict(BenchmarkConfig, self._tables.get("benchmark"), "benchmark")

    @cached_property
    def closed_loop(self) -> ClosedLoopConfig:
        """``[closed_loop]`` without ``episodes``, which says how many episodes ``vmnbench
        closed-loop`` drives (``closed_loop_episodes``), not how one is driven."""
        from sim.closedloop.env import ClosedLoopConfig

        table = self.table("closed_loop")
        table.pop("episodes", None)
        return from_dict(ClosedLoopConfig, table, "closed_loop")

    @cached_property
    def closed_loop_episodes(self) -> int | None:
        """``closed_loop.episodes``, None when unset."""
        episodes = self.table("closed_loop").get("episodes")
        if episodes is not None and type(episodes) is not int:
            raise ConfigError(f"closed_loop.episodes: expected int, got {episodes!r}")
        return episodes

    @cached_property
    def planner(self) -> PlannerConfig:
        from sim.closedloop.planner import PlannerConfig

        return from_dict(PlannerConfig, self._tables.get("planner"), "planner")

    @cached_property
    def preset(self) -> PresetConfig:
        from eval.config import PresetConfig

        return from_dict(PresetConfig, self._tables.get("preset"), "preset")
