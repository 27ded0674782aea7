"""Map AP by distance from the ego: near and far elements scored apart.

An element belongs to the band that holds its centre, the mean of its points resampled evenly
along its length (so a long line drawn with few vertices is placed by its shape, not by where
its vertices happen to be). Predictions and ground truth are both cut to a band, then scored
by ``vmn.metrics.map_ap`` as a whole split is. Near a band's edge a prediction and its ground
truth can fall on either side of it, and each then counts as a miss in its own band: the bands
say where a mapper is weak, not what its overall AP is.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from vmn.geometry import resample_polylines
from vmn.metrics import DEFAULT_THRESHOLDS, map_ap
from vmn.types import MAP_CLASSES, VectorMap

# (from, to) metres from the ego; the "beyond 15 m" is the far band.
RANGE_BANDS = ((0.0, 15.0), (15.0, math.inf))
CENTRE_SAMPLES = 100


def element_centres(vector_map: VectorMap) -> np.ndarray:
    """[E, 2] each element's centre (the mean of CENTRE_SAMPLES points evenly along it), metres."""
    if not vector_map.elements:
        return np.zeros((0, 2))
    return resample_polylines([e.points for e in vector_map.elements], CENTRE_SAMPLES).mean(axis=1)


def centre_distances(vector_map: VectorMap) -> np.ndarray:
    """[E] the distance of each element's centre from the ego, metres."""
    return np.hypot(*element_centres(vector_map).T)


def in_band(vector_map: VectorMap, low: float, high: float, distance: np.ndarray | None = None) -> VectorMap:
    """``vector_map`` with the elements whose centre lies ``low <= distance < high`` from the ego
    (``distance`` [E]: the centres' distances, when the caller has them already)."""
    if distance is None:
        distance = centre_distances(vector_map)
    keep = (distance >= low) & (distance < high)
    return replace(vector_map, elements=[e for e, kept in zip(vector_map.elements, keep) if kept])


def map_ap_by_range(preds: Sequence[VectorMap], gts: Sequence[VectorMap], metrics: Sequence[str] = ("chamfer",),
                    classes: Sequence[str] = MAP_CLASSES, bands=RANGE_BANDS,
                    thresholds: Sequence[float] = DEFAULT_THRESHOLDS) -> list[dict]:
    """Per band: ``{"from_m", "to_m" (None: no end), <metric>: {"mAP", "per_class": {cls: AP}}}``."""
    for low, high in bands:
        if not 0.0 <= low < high:
            raise ValueError(f"range band: expected 0 <= from < to, got ({low}, {high})")
    # Each element's centre once, whatever the number of bands.
    pred_distances = [centre_distances(m) for m in preds]
    gt_distances = [centre_distances(m) for m in gts]
    results = []
    for low, high in bands:
        band_preds = [in_band(m, low, high, d) for m, d in zip(preds, pred_distances)]
        band_gts = [in_band(m, low, high, d) for m, d in zip(gts, gt_distances)]
        entry: dict = {"from_m": low, "to_m": None if math.isinf(high) else high}
        for metric in metrics:
            scored = map_ap(band_preds, band_gts, metric, thresholds, classes=classes)
            entry[metric] = {"mAP": scored["mAP"],
                             "per_class": {c: v["AP"] for c, v in scored["per_class"].items()}}
        results.append(entry)
    return results
