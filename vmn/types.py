"""The suite's data types: map elements, maps, sensor frames, agent tracks, forecasts.

Plain dataclasses with numpy arrays inside. Every constructor validates its input
and raises ``ValueError`` naming the offending field, so bad data fails where it
enters rather than deep inside a model or a metric.

Frames and units: ego frame x forward, y left, metres; times in
seconds.
"""
from __future__ import annotations


from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

#: The paper's three classes, in the order the model and reports use.
MAP_CLASSES: tuple[str, ...] = ("ped_crossing", "divider", "boundary")
#: All labels a ``MapElement`` may carry (``centerline`` is the optional fourth class).
LABELS: tuple[str, ...] = MAP_CLASSES + ("centerline",)

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Window:
    """The perception window in the ego frame, metres: x in [xmin, xmax], y in [ymin, ymax]."""

    xmin: float = -30.0
    xmax: float = 30.0
    ymin: float = -15.0
    ymax: float = 15.0

    def __post_init__(self):
        values = (self.xmin, self.xmax, self.ymin, self.ymax)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"window: bounds must be finite, got {values}")
        if not (self.xmin < self.xmax and self.ymin < self.ymax):
            raise ValueError(f"window: need xmin < xmax and ymin < ymax, got {values}")

    @property
    def size(self) -> tuple[float, float]:
        return (self.xmax - self.xmin, self.ymax - self.ymin)

    def to_dict(self) -> dict:
        return {"x": [float(self.xmin), float(self.xmax)], "y": [float(self.ymin), float(self.ymax)]}

    @classmethod
    def from_dict(cls, data: dict) -> "Window":
        try:
            (xmin, xmax), (ymin, ymax) = data["x"], data["y"]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"window: expected {{'x': [xmin, xmax], 'y': [ymin, ymax]}}, got {data!r}") from err
        return cls(float(xmin), float(xmax), float(ymin), float(ymax))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask, shape [N], of the points (shape [N, 2]) inside the closed window."""
        points = np.asarray(points, dtype=np.float64)
        return (
            (points[:, 0] >= self.xmin) & (points[:, 0] <= self.xmax)
            & (points[:, 1] >= self.ymin) & (points[:, 1] <= self.ymax)
        )


DEFAULT_WINDOW = Window()

#: Metres. A coordinate beyond this (10,000 km) is in no map frame: garbage or the wrong unit.
#: Far larger ones (above ~1e154) overflow float64 when the map metrics square distances, and
#: silently zero a class's AP.
MAX_COORDINATE = 1e7


def as_points(points, name: str = "points") -> np.ndarray:
    """``points`` as a finite float64 array of shape [N, 2] with N >= 2, within ``MAX_COORDINATE``
    of the origin, or a ValueError."""
    try:
        array = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: not a numeric array ({err})") from err
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {array.shape}")
    if array.shape[0] < 2:
        raise ValueError(f"{name}: a polyline needs at least 2 points, got {array.shape[0]}")
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0, 0])
        raise ValueError(f"{name}: non-finite coordinate (NaN or inf) at point {bad}")
    if np.abs(array).max() > MAX_COORDINATE:
        bad = int(np.argwhere(np.abs(array) > MAX_COORDINATE)[0, 0])
        raise ValueError(f"{name}: coordinate beyond {MAX_COORDINATE:g} m at point {bad}")
    return array


@dataclass
class MapElement:
    """One polyline of a vectorized map.

    Attributes:
        label: one of ``LABELS``.
        points: [N, 2] float64, ordered, metres, ego frame; a closed polyline
            repeats its first point at the end.
        score: instance confidence in [0, 1] (1.0 for ground truth).
        point_scores: optional [N] per-vertex confidences from the generator.
    """

    label: str
    points: np.ndarray
    score: float = 1.0
    point_scores: np.ndarray | None = None

    def __post_init__(self):
        if self.label not in LABELS:
            raise ValueError(f"label: unknown label {self.label!r}; expected one of {', '.join(LABELS)}")
        self.points = as_points(self.points)
        try:
            self.score = float(self.score)
        except (TypeError, ValueError) as err:
            raise ValueError(f"score: not a number ({self.score!r})") from err
        if not (0.0 <= self.score <= 1.0):
            raise ValueError(f"score: must be in [0, 1], got {self.score}")
        if self.point_scores is not None:
            scores = np.array(self.point_scores, dtype=np.float64)
            if scores.shape != (len(self.points),):
                raise ValueError(
                    f"point_scores: expected {len(self.points)} values (one per point), got shape {scores.shape}"
                )
            if not np.all(np.isfinite(scores)):
                raise ValueError("point_scores: non-finite value (NaN or inf)")
            self.point_scores = scores

    def with_points(self, points: np.ndarray) -> "MapElement":
        """This element with ``points`` (float64, the shape of its own) in their place; label and
        scores kept. For an element moved rigidly, whose points stay finite if the move is: the
        checks of ``__post_init__`` are not run again, since the forecasting samples move every
        map element into each agent's frame (over 800,000 of them in one benchmark run)."""
        if not isinstance(points, np.ndarray) or points.shape != self.points.shape or points.dtype != np.float64:
            raise ValueError(f"points: expected a float64 array of shape {self.points.shape}")
        moved = object.__new__(type(self))   # copy.copy, without the cost of its generic protocol
        moved.__dict__.update(self.__dict__, points=points)
        return moved

    @property
    def is_closed(self) -> bool:
        return len(self.points) > 2 and bool(np.array_equal(self.points[0], self.points[-1]))

    def to_dict(self) -> dict:
        out = {"label": self.label, "points": self.points.tolist(), "score": self.score}
        if self.point_scores is not None:
            out["point_scores"] = self.point_scores.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "MapElement":
        if not isinstance(data, dict):
            raise ValueError(f"element: expected an object, got {type(data).__name__}")
        for key in ("label", "points"):
            if key not in data:
                raise ValueError(f"{key}: missing")
        unknown = set(data) - {"label", "points", "score", "point_scores"}
        if unknown:
            raise ValueError(f"{sorted(unknown)[0]}: unknown field")
        return cls(data["label"], data["points"], data.get("score", 1.0), data.get("point_scores"))

    def __eq__(self, other) -> bool:
        if not isinstance(other, MapElement):
            return NotImplemented
        same_scores = (self.point_scores is None and other.point_scores is None) or (
            self.point_scores is not None and other.point_scores is not None
            and np.array_equal(self.point_scores, other.point_scores)
        )
        return (self.label == other.label and self.score == other.score
                and np.array_equal(self.points, other.points) and same_scores)


@dataclass
class VectorMap:
    """The map elements of one frame, in its ego frame, inside ``window``."""

    frame_id: str
    elements: list[MapElement] = field(default_factory=list)
    window: Window = DEFAULT_WINDOW

    def __post_init__(self):
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise ValueError(f"frame_id: expected a non-empty string, got {self.frame_id!r}")
        if isinstance(self.window, dict):
            self.window = Window.from_dict(self.window)
        if not isinstance(self.window, Window):
            raise ValueError(f"window: expected a Window, got {type(self.window).__name__}")
        self.elements = list(self.elements)
        for i, element in enumerate(self.elements):
            if not isinstance(element, MapElement):
                raise ValueError(f"elements[{i}]: expected a MapElement, got {type(element).__name__}")

    def of_class(self, label: str) -> list[MapElement]:
        return [e for e in self.elements if e.label == label]

    def to_dict(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "frame_id": self.frame_id,
            "window": self.window.to_dict(),
            "elements": [e.to_dict() for e in self.elements],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "VectorMap":
        if not isinstance(data, dict):
            raise ValueError(f"map: expected a JSON object, got {type(data).__name__}")
        version = data.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(f"schema_version: expected {SCHEMA_VERSION}, got {version!r}")
        if "frame_id" not in data:
            raise ValueError("frame_id: missing")
        window = Window.from_dict(data["window"]) if "window" in data else DEFAULT_WINDOW
        raw_elements = data.get("elements", [])
        if not isinstance(raw_elements, list):
            raise ValueError("elements: expected a list")
        elements = []
        for i, raw in enumerate(raw_elements):
            try:
                elements.append(MapElement.from_dict(raw))
            except ValueError as err:
                raise ValueError(f"elements[{i}].{err}") from None
        return cls(data["frame_id"], elements, window)


@dataclass
class Camera:
    """One camera image with its calibration.

    Attributes:
        name: e.g. ``CAM_FRONT``.
        image: [H, W, 3] uint8.
        intrinsics: [3, 3] pinhole matrix.
        extrinsics: [4, 4] ego <- camera transform (camera axes: x right, y down, z forward).
    """

    name: str
    image: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray

    def __post_init__(self):
        self.image = np.asarray(self.image)
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise ValueError(f"image: expected H x W x 3 uint8, got {self.image.shape} {self.image.dtype}")
        self.intrinsics = _finite_matrix(self.intrinsics, (3, 3), "intrinsics")
        self.extrinsics = _finite_matrix(self.extrinsics, (4, 4), "extrinsics")


@dataclass
class AgentTrack:
    """One agent over time, world frame.

    All arrays have shape [T]; ``valid`` marks the steps where the agent was observed.
    """

    track_id: str
    agent_type: str
    timestamps: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    valid: np.ndarray

    def __post_init__(self):
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        n = self.timestamps.shape[0]
        for name in ("x", "y", "heading", "speed"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},) like timestamps, got {value.shape}")
            setattr(self, name, value)
        self.valid = np.asarray(self.valid, dtype=bool)
        if self.valid.shape != (n,):
            raise ValueError(f"valid: expected shape ({n},), got {self.valid.shape}")
        if n > 1 and not np.all(np.diff(self.timestamps) > 0):
            raise ValueError("timestamps: must be strictly increasing")
        observed = np.stack([self.x, self.y, self.heading, self.speed])[:, self.valid]
        if not np.all(np.isfinite(observed)):
            raise ValueError("x/y/heading/speed: non-finite value at a valid step")

    def __eq__(self, other) -> bool:
        if not isinstance(other, AgentTrack):
            return NotImplemented
        return ((self.track_id, self.agent_type, self.length, self.width)
                == (other.track_id, other.agent_type, other.length, other.width)
                and all(np.array_equal(getattr(self, name), getattr(other, name))
                        for name in ("timestamps", "x", "y", "heading", "speed", "valid")))


@dataclass
class Forecast:
    """K future trajectories of one agent and their probabilities.

    Attributes:
        trajectories: [K, T, 2] metres.
        probabilities: [K], non-negative, summing to 1.
        timestamps: optional [T] seconds of the future steps.
    """

    trajectories: np.ndarray
    probabilities: np.ndarray
    timestamps: np.ndarray | None = None

    def __post_init__(self):
        self.trajectories = np.asarray(self.trajectories, dtype=np.float64)
        self.probabilities = np.asarray(self.probabilities, dtype=np.float64)
        if self.trajectories.ndim != 3 or self.trajectories.shape[2] != 2:
            raise ValueError(f"trajectories: expected K x T x 2, got {self.trajectories.shape}")
        if self.probabilities.shape != (self.trajectories.shape[0],):
            raise ValueError(f"probabilities: expected ({self.trajectories.shape[0]},), got {self.probabilities.shape}")
        if not np.all(np.isfinite(self.trajectories)):
            raise ValueError("trajectories: non-finite value")
        if np.any(self.probabilities < 0) or not np.isclose(self.probabilities.sum(), 1.0, atol=1e-5):
            raise ValueError("probabilities: must be non-negative and sum to 1")

    def __eq__(self, other) -> bool:
        if not isinstance(other, Forecast):
            return NotImplemented
        same_times = (self.timestamps is None and other.timestamps is None) or (
            self.timestamps is not None and other.timestamps is not None
            and np.array_equal(self.timestamps, other.timestamps))
        return (np.array_equal(self.trajectories, other.trajectories)
                and np.array_equal(self.probabilities, other.probabilities) and same_times)


@dataclass
class Frame:
    """One sensor sample: cameras, LiDAR, ego pose, ground-truth map, agents.

    Attributes:
        frame_id: ``<scene id>/<frame index>``.
        timestamp: seconds.
        cameras: list of ``Camera``.
        lidar: [N, 4] float32 x, y, z, intensity in the ego frame.
        ego_pose: [4, 4] world <- ego.
        gt_map: the ground-truth ``VectorMap`` of this frame.
        agents: the agents' tracks around this frame (world frame).
    """

    frame_id: str
    timestamp: float
    cameras: Sequence[Camera]
    lidar: np.ndarray
    ego_pose: np.ndarray
    gt_map: VectorMap
    agents: Sequence[AgentTrack] = ()

    def __post_init__(self):
        self.lidar = np.asarray(self.lidar, dtype=np.float32)
        if self.lidar.ndim != 2 or self.lidar.shape[1] != 4:
            raise ValueError(f"lidar: expected N x 4 (x, y, z, intensity), got {self.lidar.shape}")
        if not np.all(np.isfinite(self.lidar)):
            raise ValueError("lidar: non-finite value")
        self.ego_pose = _finite_matrix(self.ego_pose, (4, 4), "ego_pose")
        if not isinstance(self.gt_map, VectorMap):
            raise ValueError(f"gt_map: expected a VectorMap, got {type(self.gt_map).__name__}")


def _finite_matrix(value, shape: tuple[int, int], name: str) -> np.ndarray:
    matrix = np.asarray(value, dtype=np.float64)
    if matrix.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name}: non-finite value")
    return matrix
