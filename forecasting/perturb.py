"""Named, seeded degradations of a ground-truth map, each with one strength parameter.

``perturb(vector_map, name, strength, rng)`` returns a new map. Every perturbation
draws its random numbers independently of ``strength`` and then scales or
thresholds them by it, so for one seed a larger strength always degrades at least
as much (the property the tests check):

==================  ==========================================================
name                strength means
==================  ==========================================================
``vertex_jitter``   std. dev. (m) of i.i.d. Gaussian noise on every vertex
``lateral_shift``   offset (m) of the whole map along the ego y axis (random sign)
``dropout``         probability that an element is removed
``false_positive``  false elements added per true element (randomly rounded)
``class_flip``      probability that an element's label becomes another class
``truncation``      fraction of each element's length cut away (random end)
==================  ==========================================================

Elements keep ``score`` 1.0 and no ``point_scores``: a perturbed map is a degraded
ground truth, not a model's output.
"""
from __future__ import annotations

import numpy as np

from vmn.geometry import polyline_length
from vmn.types import MAP_CLASSES, MapElement, VectorMap

PERTURBATIONS = ("vertex_jitter", "lateral_shift", "dropout", "false_positive", "class_flip", "truncation")
#: Length range (m) of the random straight false-positive elements.
FALSE_POSITIVE_LENGTH = (5.0, 20.0)


def check_perturbation(name: str, strength: float) -> float:
    """``strength`` as a float if ``name`` takes it, else a ValueError (before any map is touched)."""
    if name not in PERTURBATIONS:
        raise ValueError(f"perturbation: unknown {name!r}; expected one of {', '.join(PERTURBATIONS)}")
    strength = float(strength)
    if not np.isfinite(strength) or strength < 0:
        raise ValueError(f"perturbation strength: must be a finite number >= 0, got {strength}")
    if name in ("dropout", "class_flip", "truncation") and strength > 1:
        raise ValueError(f"perturbation strength: {name} takes a fraction in [0, 1], got {strength}")
    return strength


def perturb(vector_map: VectorMap, name: str, strength: float, rng: np.random.Generator) -> VectorMap:
    strength = check_perturbation(name, strength)
    elements = globals()[f"_{name}"](list(vector_map.elements), strength, rng, vector_map)
    return VectorMap(vector_map.frame_id, elements, vector_map.window)


def _element(label: str, points: np.ndarray) -> MapElement:
    return MapElement(label, points, 1.0, None)


def _vertex_jitter(elements, strength, rng, vector_map):
    out = []
    for e in elements:
        noise = rng.standard_normal(e.points.shape) * strength
        if e.is_closed:
            noise[-1] = noise[0]  # a closed outline stays closed
        out.append(_element(e.label, e.points + noise))
    return out


def _lateral_shift(elements, strength, rng, vector_map):
    offset = np.array([0.0, strength * rng.choice([-1.0, 1.0])])
    return [_element(e.label, e.points + offset) for e in elements]


def _dropout(elements, strength, rng, vector_map):
    draws = rng.random(len(elements))
    return [_element(e.label, e.points) for e, u in zip(elements, draws) if u >= strength]


def _false_positive(elements, strength, rng, vector_map):
    # The count is monotone in strength for a fixed draw, and each candidate takes
    # the same draws in the same order, so a larger strength adds a superset.
    w = vector_map.window
    count = int(np.floor(strength * max(len(elements), 1) + rng.random()))
    out = [_element(e.label, e.points) for e in elements]
    for _ in range(count):
        start = rng.uniform([w.xmin, w.ymin], [w.xmax, w.ymax])
        angle = rng.uniform(-np.pi, np.pi)
        length = rng.uniform(*FALSE_POSITIVE_LENGTH)
        end = start + length * np.array([np.cos(angle), np.sin(angle)])
        label = MAP_CLASSES[rng.integers(len(MAP_CLASSES))]
        out.append(_element(label, np.linspace(start, end, 5)))
    return out


def _class_flip(elements, strength, rng, vector_map):
    out = []
    for e in elements:
        u, pick = rng.random(), rng.integers(len(MAP_CLASSES) - 1)
        label = e.label
        if u < strength:
            others = [c for c in MAP_CLASSES if c != e.label]
            label = others[pick]
        out.append(_element(label, e.points))
    return out


def _truncation(elements, strength, rng, vector_map):
    out = []
    for e in elements:
        from_start = rng.random() < 0.5
        keep = 1.0 - strength
        if keep <= 0:
            continue
        out.append(_element(e.label, _cut(e.points, keep, from_start)))
    return out


def _cut(points: np.ndarray, keep: float, from_start: bool) -> np.ndarray:
    """The first (or last) ``keep`` fraction of the polyline by arc length."""
    if keep >= 1.0:
        return points.copy()
    if not from_start:
        return _cut(points[::-1], keep, True)[::-1]
    segment = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(segment)])
    target = keep * polyline_length(points)
    last = int(np.searchsorted(arc, target, side="right"))
    kept = points[:last]
    if last < len(points) and segment[last - 1] > 0:
        t = (target - arc[last - 1]) / segment[last - 1]
        kept = np.concatenate([kept, [points[last - 1] * (1 - t) + points[last] * t]])
    if len(kept) < 2 or polyline_length(kept) <= 0:
        kept = np.stack([points[0], points[0] + (points[1] - points[0]) * 1e-3])
    return kept
