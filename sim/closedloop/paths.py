"""Polylines the planner drives along, in the ego frame: their length, extension, sideways
offset, sampling by arc length, and a piece behind the ego. Points are [N, 2] in metres.
"""
from __future__ import annotations

import numpy as np


def arc_length(line: np.ndarray) -> float:
    """Metres along ``line``. The planner's own sum of ``hypot`` rather than
    ``vmn.geometry.polyline_length``: rounding apart, they agree, and the planner's closed-loop
    results were recorded with this one."""
    return float(np.sum(np.hypot(*np.diff(line, axis=0).T)))


def extended(line: np.ndarray, length: float) -> np.ndarray:
    """The line continued straight along its last direction until it is ``length`` metres long:
    the map ends at the window, the rollouts go further."""
    missing = length - arc_length(line)
    if missing <= 0:
        return line
    direction = line[-1] - line[-2]
    direction = direction / (np.linalg.norm(direction) + 1e-9)
    extra = line[-1] + direction * np.arange(1.0, np.ceil(missing) + 1)[:, None]
    return np.vstack([line, extra])


def offset_sideways(path: np.ndarray, offset: float) -> np.ndarray:
    """``path`` moved ``offset`` metres to its left (negative: to its right) at every point."""
    if offset == 0.0:
        return path
    tangent = np.gradient(path, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / (np.linalg.norm(tangent, axis=1, keepdims=True)
                                                                  + 1e-9)
    return path + offset * normal


def poses_along(path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [..., 2] and headings [...] (rad) at arc lengths ``s`` [...] along ``path``; the
    heading is that of the chord from 0.5 m before to 0.5 m after, which a kink does not flip."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=-1)
    tangent = np.stack([np.interp(s + 0.5, arc, path[:, 0]) - np.interp(s - 0.5, arc, path[:, 0]),
                        np.interp(s + 0.5, arc, path[:, 1]) - np.interp(s - 0.5, arc, path[:, 1])], axis=-1)
    return xy, np.arctan2(tangent[..., 1], tangent[..., 0])


def with_tail(path: np.ndarray, length: float) -> np.ndarray:
    """``path`` (starting at the ego) with a straight piece ``length`` metres behind it."""
    direction = path[1] - path[0]
    direction = direction / (np.linalg.norm(direction) + 1e-9)
    return np.vstack([path[0] - direction * length, path])
