"""Where the forecaster's map comes from: one interface, four sources.

A map source is a callable ``source(frame) -> VectorMap | None`` giving the ego's
map of that frame in its ego frame:

- ``none``: always None; the model then runs without its map aggregator.
- ``gt``: the frame's ground-truth map.
- ``pred``: a map read from a JSON Lines file (``vmnbench predict-map``), by frame id.
- ``perturbed``: the ground truth degraded by a named perturbation (``perturb.py``),
  seeded per frame so the same frame always gets the same degraded map.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forecasting.perturb import PERTURBATIONS, perturb
from vmn.io import read_maps
from vmn.types import Frame, VectorMap

MAP_SOURCES = ("none", "gt", "pred", "perturbed")


class NoMap:
    name = "none"

    def __call__(self, frame: Frame) -> None:
        return None


class GroundTruthMap:
    name = "gt"

    def __call__(self, frame: Frame) -> VectorMap:
        return frame.gt_map


class PredictedMap:
    """Maps from a JSON Lines file; a frame without a line is an error, not an empty map."""

    name = "pred"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.maps = {m.frame_id: m for m in read_maps(self.path)}

    def __call__(self, frame: Frame) -> VectorMap:
        try:
            return self.maps[frame.frame_id]
        except KeyError:
            raise ValueError(f"{self.path}: no predicted map for frame {frame.frame_id!r}") from None


@dataclass
class PerturbedMap:
    perturbation: str
    strength: float
    seed: int = 0
    name: str = "perturbed"

    def __post_init__(self):
        if self.perturbation not in PERTURBATIONS:
            raise ValueError(f"perturbation: unknown {self.perturbation!r}; "
                             f"expected one of {', '.join(PERTURBATIONS)}")

    def __call__(self, frame: Frame) -> VectorMap:
        # Seeded by (seed, frame id) so a frame's map does not depend on visiting order.
        rng = np.random.default_rng([self.seed, zlib.crc32(frame.frame_id.encode())])
        return perturb(frame.gt_map, self.perturbation, self.strength, rng)


def build_map_source(name: str, pred_maps: str | Path | None = None, perturbation: str | None = None,
                     strength: float = 0.0, seed: int = 0):
    if name == "none":
        return NoMap()
    if name == "gt":
        return GroundTruthMap()
    if name == "pred":
        if pred_maps is None:
            raise ValueError("map source 'pred' needs a predicted-map file (--pred-maps FILE.jsonl)")
        return PredictedMap(pred_maps)
    if name == "perturbed":
        if perturbation is None:
            raise ValueError(f"map source 'perturbed' needs a perturbation: one of {', '.join(PERTURBATIONS)}")
        return PerturbedMap(perturbation, strength, seed)
    raise ValueError(f"map source: unknown {name!r}; expected one of {', '.join(MAP_SOURCES)}")
