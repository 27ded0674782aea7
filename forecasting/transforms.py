"""2-D rigid transforms between the world, ego and agent-centred frames.

An agent-centred frame has its origin at the agent's last observed position and
its x axis along the agent's heading at that step (y to the left). Transforms
are 3 x 3 homogeneous matrices; ``a_from_b`` maps points in frame b to frame a.
"""
from __future__ import annotations

import numpy as np

from vmn.types import VectorMap


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    """[3, 3] matrix of the frame at (x, y) rotated by yaw, i.e. parent <- child."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_from_pose(pose: np.ndarray) -> np.ndarray:
    """The planar part of a [4, 4] pose (rotation about z and the x, y translation)."""
    pose = np.asarray(pose, dtype=np.float64)
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    return se2(pose[0, 3], pose[1, 3], yaw)


def invert(transform: np.ndarray) -> np.ndarray:
    rotation, translation = transform[:2, :2], transform[:2, 2]
    out = np.eye(3)
    out[:2, :2] = rotation.T
    out[:2, 2] = -rotation.T @ translation
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [..., 2] mapped by the [3, 3] transform."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:2, :2].T + transform[:2, 2]


def yaw_of(transform: np.ndarray) -> float:
    return float(np.arctan2(transform[1, 0], transform[0, 0]))


def wrap_angle(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def check_finite(transform: np.ndarray) -> None:
    """Refuse a transform with a NaN or inf entry (it would move every point to NaN silently)."""
    if not np.all(np.isfinite(transform)):
        raise ValueError(f"transform_map: the transform has a non-finite entry (NaN or inf pose?): {transform.tolist()}")


def transform_map(vector_map: VectorMap, transform: np.ndarray) -> VectorMap:
    """The map's elements mapped by ``transform``; labels and scores kept.

    The returned map keeps the source map's window, which stays the window of the
    frame the map was made in (the window is not a box in the new frame).
    """
    check_finite(transform)
    elements = [e.with_points(apply(transform, e.points)) for e in vector_map.elements]
    return VectorMap(vector_map.frame_id, elements, vector_map.window)
