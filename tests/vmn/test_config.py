"""TOML tables -> dataclasses (vmn/config.py): every kind of field is checked, with an error
that names the table, the key and what the field allows."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import pytest

from vmn.config import ConfigError, from_dict

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Inner:
    width: int = 2


@dataclass
class Section:
    mode: Literal["fast", "exact"] = "fast"
    level: Literal[1, 2] = 1
    limit: Optional[float] = None
    name: str | None = None
    classes: str | tuple[str, ...] = "auto"
    options: dict = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)
    lr: float = 1e-3


def test_good_values_pass_and_are_converted_as_before():
    built = from_dict(Section, {"mode": "exact", "level": 2, "limit": 3, "name": "x", "classes": ["a", "b"],
                                "options": {"epochs": 1}, "weights": {"a": 1}, "inner": {"width": 4}, "lr": 1},
                      "sec")
    assert built == Section("exact", 2, 3.0, "x", ("a", "b"), {"epochs": 1}, {"a": 1.0}, Inner(4), 1.0)
    assert isinstance(built.limit, float) and isinstance(built.weights["a"], float)
    assert from_dict(Section, {"limit": None, "name": None, "classes": "paper"}, "sec") == Section(classes="paper")
    assert from_dict(Section, None, "sec") == Section()


@pytest.mark.parametrize("table, message", [
    ({"mode": "slow"}, "sec.mode: expected one of 'fast', 'exact', got 'slow'"),
    ({"level": 3}, "sec.level: expected one of 1, 2, got 3"),
    ({"level": True}, "sec.level: expected one of 1, 2, got True"),       # a bool is no Literal int
    ({"level": "1"}, "sec.level: expected one of 1, 2, got '1'"),
    ({"limit": "3"}, "sec.limit: expected float or None, got '3'"),
    ({"name": 3}, "sec.name: expected str or None, got 3"),
    ({"classes": 3}, r"sec.classes: expected str or a list of str, got 3"),
    ({"classes": ["a", 3]}, r"sec.classes: expected str or a list of str, got \['a', 3\]"),
    ({"options": 3}, "sec.options: expected a table, got 3"),
    ({"options": ["epochs"]}, r"sec.options: expected a table, got \['epochs'\]"),
    ({"weights": {"a": "heavy"}}, "sec.weights.a: expected float, got 'heavy'"),
    ({"inner": 3}, "sec.inner: expected a table, got 3"),
    ({"inner": {"width": "4"}}, "sec.inner.width: expected int, got '4'"),
    ({"lr": "0.1"}, "sec.lr: expected float, got '0.1'"),
    ({"lr": True}, "sec.lr: expected float, got True"),
])
def test_a_wrong_value_is_refused_naming_the_table_key_and_allowed_values(table, message):
    with pytest.raises(ConfigError, match=f"^{message}$"):
        from_dict(Section, table, "sec")


def test_a_config_error_is_a_value_error():
    with pytest.raises(ValueError):
        from_dict(Section, {"mode": "slow"}, "sec")


@pytest.mark.parametrize("preset", sorted(p.stem for p in (REPO / "configs").glob("*.toml")))
def test_every_shipped_preset_parses(preset):
    """Each table of each preset in configs/ (the installed package's copies are these files:
    pyproject.toml maps vmnbench_resources.configs onto configs/) fills its section of RunConfig,
    the dataclass of the package that owns it."""
    from eval.benchmark_config import BenchmarkConfig, PredForecastConfig
    from eval.config import TABLES, PresetConfig, load_config
    from eval.resources import resolve_config
    from forecasting.model import ForecastModelConfig
    from forecasting.samples import ForecastDataConfig
    from forecasting.train import ForecastTrainConfig
    from sim.closedloop.env import ClosedLoopConfig
    from sim.closedloop.planner import PlannerConfig
    from sim.config import DataConfig, SensorConfig
    from vmn.model.config import MapModelConfig, MapTrainConfig

    sections = {"data": DataConfig, "sensors": SensorConfig, "map_model": MapModelConfig,
                "map_train": MapTrainConfig, "forecast_data": ForecastDataConfig,
                "forecast_model": ForecastModelConfig, "forecast_train": ForecastTrainConfig,
                "forecast_pred": PredForecastConfig, "benchmark": BenchmarkConfig,
                "closed_loop": ClosedLoopConfig, "planner": PlannerConfig, "preset": PresetConfig}
    assert set(sections) == set(TABLES)
    for path in {REPO / "configs" / f"{preset}.toml", resolve_config(preset)}:
        config = load_config(path)
        assert set(config.tables) <= set(sections)
        for name, cls in sections.items():
            assert isinstance(getattr(config, name), cls)
