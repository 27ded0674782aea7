"""A road user's states over time (``Trace``) and its oriented boxes: the geometry that the
closed-loop score (``metrics.py``) and the planner's proposal scoring (``scoring.py``) share.

A trace's boxes are computed once and kept: the planner scores some fifteen proposals a step
against the same forecast traces, and each asks for the agents' boxes. So that a kept box is
never stale, a trace's arrays are read-only views, and setting a field anew drops the boxes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trace:
    """One road user's states over an episode: arrays of shape [T] (valid marks observed steps)."""

    timestamps: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    valid: np.ndarray | None = None
    kind: str = "vehicle"                      # vehicle | pedestrian | static
    _boxes: dict = field(default_factory=dict, init=False, repr=False, compare=False)   # computed boxes, by use

    def __post_init__(self):
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        for name in ("x", "y", "heading", "speed"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
            if getattr(self, name).shape != self.timestamps.shape:
                raise ValueError(f"{name}: expected shape {self.timestamps.shape} like timestamps")
        self.valid = (np.ones(len(self.timestamps), bool) if self.valid is None
                      else np.asarray(self.valid, dtype=bool))

    def __setattr__(self, name, value):
        if isinstance(value, np.ndarray):   # a view of the caller's array, read-only: the caller's stays writable
            value = _read_only(value.view())
        super().__setattr__(name, value)
        if name != "_boxes" and "_boxes" in self.__dict__:
            self._boxes.clear()

    def corners(self) -> np.ndarray:
        """[T, 4, 2] footprint corners (read-only)."""
        if "now" not in self._boxes:
            self._boxes["now"] = _read_only(box_corners(self.x, self.y, self.heading, self.length, self.width))
        return self._boxes["now"]

    def projected(self, horizons: np.ndarray) -> np.ndarray:
        """[H, T, 4, 2] the boxes moved ahead at constant velocity by each horizon (s) (read-only)."""
        key = ("projected", horizons.tobytes())
        if key not in self._boxes:
            self._boxes[key] = _read_only(projected_boxes(self, horizons))
        return self._boxes[key]


@dataclass(frozen=True)
class Traces:
    """R candidate traces of one road user over the same timestamps [T] (the planner's
    proposals): states [R, T], one box size. The boxes are those ``Trace`` computes, row by
    row, in one numpy pass for all R."""

    timestamps: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: float
    width: float

    def __post_init__(self):
        for name in ("x", "y", "heading", "speed"):
            if getattr(self, name).shape != (len(self), len(self.timestamps)):
                raise ValueError(f"{name}: expected shape [R, {len(self.timestamps)}] like x")

    def __len__(self) -> int:
        return self.x.shape[0]

    def trace(self, row: int) -> Trace:
        """Row ``row`` as a ``Trace``."""
        return Trace(self.timestamps, self.x[row], self.y[row], self.heading[row], self.speed[row], self.length,
                     self.width)

    def corners(self) -> np.ndarray:
        """[R, T, 4, 2] footprint corners."""
        return box_corners(self.x, self.y, self.heading, self.length, self.width)

    def projected(self, horizons: np.ndarray) -> np.ndarray:
        """[R, H, T, 4, 2]: ``Trace.projected`` of every row."""
        return projected_boxes(self, horizons)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False   # a kept box changed in place would be wrong for every later reader
    return array


#: m by which the circumcircle cut in ``boxes_overlap`` is widened: far more than its rounding,
#: so that only the separating-axis test decides whether boxes touch.
CIRCLE_SLACK = 1e-6


def projected_boxes(trace: Trace | Traces, horizons: np.ndarray) -> np.ndarray:
    """[..., H, T, 4, 2] the boxes of ``trace`` (states [..., T]) moved ahead at constant velocity
    by each of the H horizons (s)."""
    reach = trace.speed[..., None, :] * horizons[:, None]                                   # [..., H, T]
    x = trace.x[..., None, :] + np.cos(trace.heading)[..., None, :] * reach
    y = trace.y[..., None, :] + np.sin(trace.heading)[..., None, :] * reach
    return box_corners(x, y, np.broadcast_to(trace.heading[..., None, :], x.shape), trace.length, trace.width)


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """[..., 4, 2] corners, in order around each box, of oriented boxes centred at (x, y) [...]."""
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    cos, sin = np.cos(heading)[..., None], np.sin(heading)[..., None]
    return np.stack([x[..., None] + cos * half[:, 0] - sin * half[:, 1],
                     y[..., None] + sin * half[:, 0] + cos * half[:, 1]], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[...] whether rectangles ``a`` and ``b`` ([..., 4, 2] corners in order) touch or overlap.

    The separating-axis test: two convex shapes are apart exactly when their projections
    onto some edge normal of one of them are apart. The same answer as
    ``shapely.intersects`` on the polygons, without building them (the planner asks this
    thousands of times a step)."""
    a, b = np.broadcast_arrays(a, b)
    shape = a.shape[:-2]
    a, b = a.reshape(-1, 4, 2), b.reshape(-1, 4, 2)
    # A cheap first cut: boxes whose circumcircles stay apart (by more than rounding) are apart.
    # The exact test below decides every other pair.
    centre_a, centre_b = (a[:, 0] + a[:, 2]) / 2, (b[:, 0] + b[:, 2]) / 2                # [N, 2]
    radius_a = np.hypot(*(a[:, 0] - centre_a).T)
    radius_b = np.hypot(*(b[:, 0] - centre_b).T)
    overlap = np.hypot(*(centre_a - centre_b).T) <= radius_a + radius_b + CIRCLE_SLACK
    if overlap.any():
        a, b = a[overlap], b[overlap]
        edges = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # [N, 4 axes, 2]
        (low_a, high_a), (low_b, high_b) = (_extent_along(edges, box) for box in (a, b))   # [N, 4 axes]
        overlap[overlap] = ~((high_a < low_b) | (high_b < low_a)).any(-1)
    return overlap.reshape(shape)


def _extent_along(edges: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and highest projections ([N, E]) of the four corners of each ``box`` [N, 4, 2]
    onto the normals of its ``edges`` [N, E, 2] (unnormalised: only their order matters). Plain
    products and the four corners compared pairwise: a small reduction axis costs numpy more than
    the arithmetic."""
    on = [box[:, None, k, 1] * edges[..., 0] - box[:, None, k, 0] * edges[..., 1] for k in range(4)]   # 4 x [N, E]
    return (np.minimum(np.minimum(on[0], on[1]), np.minimum(on[2], on[3])),
            np.maximum(np.maximum(on[0], on[1]), np.maximum(on[2], on[3])))


def overlaps_each(boxes: np.ndarray, others: list[np.ndarray]) -> list[np.ndarray]:
    """``boxes_overlap(boxes, other)`` for each of ``others``, in one call when they have one
    shape (the agents of one planning step do): the same answers, one numpy pass instead of one
    an agent."""
    if len({other.shape for other in others}) == 1:
        return list(boxes_overlap(boxes[None], np.stack(others)))
    return [boxes_overlap(boxes, other) for other in others]
