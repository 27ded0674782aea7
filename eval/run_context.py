"""What the stages of one ``vmnbench run`` share (``eval/benchmark.py`` builds it once)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from eval.benchmark_config import BenchmarkConfig
from eval.run_config import RunConfig
from eval.stages import Stages
from forecasting.samples import ForecastDataConfig


@dataclass(frozen=True)
class RunContext:
    """What the stages of one ``vmnbench run`` share; each stage takes it instead of a list of
    its parts. ``data_dir`` and ``data_hash`` are set once the dataset is generated."""

    config: RunConfig                  # the run's config, its class protocol applied
    classes: tuple[str, ...]           # the class protocol (eval/map_protocol.py)
    seed: int
    out_dir: Path
    stages: Stages
    log: Callable[[str], None]
    data_dir: Path | None = None
    data_hash: str | None = None       # sha256 of the dataset's manifest

    @property
    def bench(self) -> BenchmarkConfig:
        return self.config.benchmark

    @property
    def forecast_data(self) -> ForecastDataConfig:
        return self.config.forecast_data
