"""The class protocol of a run (``vmn/protocol.py``): which classes every map setting of a
benchmark run hands its forecasters and the planner, and how a config is held to it.

``protocol_classes`` resolves ``benchmark.map_classes``; ``with_protocol`` writes the result into
``forecast_model.map_classes``, so card matching, training and the forecasters' files all see
the one class set; ``check_given_classes`` refuses a ``--pred-maps`` file that never draws a class
of the set.
"""
from __future__ import annotations

from pathlib import Path

from eval.run_config import RunConfig
from vmn.config import ConfigError
from vmn.protocol import protocol_name


def protocol_classes(config: RunConfig, pred_maps) -> tuple[str, ...]:
    """The run's class set: ``benchmark.map_classes``, or with "auto" the classes the map model
    under test predicts (``map_model.classes``; the paper's three for ``--pred-maps``). A set the
    map model cannot produce is refused."""
    from vmn.types import MAP_CLASSES

    bench = config.benchmark
    if pred_maps is not None:
        return MAP_CLASSES if bench.map_classes == "auto" else bench.map_classes
    predicted = tuple(config.map_model.classes)
    if bench.map_classes == "auto":
        return predicted
    missing = [label for label in bench.map_classes if label not in predicted]
    if missing:
        raise ConfigError(f"benchmark.map_classes: the map model predicts {', '.join(predicted)}, not "
                          f"{missing[0]!r}; choose classes among those (or \"auto\")")
    return bench.map_classes


def with_protocol(config: RunConfig, classes: tuple[str, ...]) -> RunConfig:
    """``config`` with ``forecast_model.map_classes`` set to the run's class set, which decides
    what every forecaster of the run reads; a config that sets it otherwise is refused."""
    if "map_classes" in config.table("forecast_model"):
        own = config.forecast_model.map_classes
        if own != classes:
            raise ConfigError(f"forecast_model.map_classes: a benchmark run's forecasters read the protocol's "
                              f"classes ({', '.join(classes)}, benchmark.map_classes), not {', '.join(own)}; "
                              f"leave it out")
    return config.with_table("forecast_model", map_classes=list(classes))


def protocol_summary(config: RunConfig, classes: tuple[str, ...]) -> dict:
    """What ``metrics.json`` says of the protocol: its name, classes, and what each setting reads."""
    from forecasting.map_sources import reads_vector_map

    lanes = config.forecast_model.lane_centres
    return {"name": protocol_name(classes), "classes": list(classes), "lane_centres": lanes,
            "settings": {source: list(classes) if reads_vector_map(source) else []
                         for source in (*config.benchmark.forecast_settings, "perturbed")}}


def check_given_classes(maps, path: Path, classes: tuple[str, ...]) -> None:
    """Refuse a ``--pred-maps`` file (its ``maps``, every frame it holds) that never draws a class
    of the protocol: its setting would be scored as if that class were always missed, and the
    forecaster would never see it."""
    seen = {element.label for vector_map in maps for element in vector_map.elements}
    missing = [label for label in classes if label not in seen]
    if missing:
        raise ValueError(f"--pred-maps {path}: no element of class {missing[0]!r} in any frame, but the "
                         f"protocol's classes are {', '.join(classes)} (benchmark.map_classes)")
