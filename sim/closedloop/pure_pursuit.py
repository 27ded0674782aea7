"""Pure pursuit: the steering angle that takes highway-env's kinematic bicycle through a point
of the planned trajectory a lookahead distance ahead (ego frame, x forward, y left; left
turns positive).

Pure pursuit drives the arc through the ego and that point; on a curve of radius R it cuts
inside, along a circle of radius sqrt(R^2 - L^2) for a lookahead L, so the lookahead is kept
short (highway-env's hairpins have radii of 15 to 20 m).
"""
from __future__ import annotations

import numpy as np


def pure_pursuit_steering(trajectory: np.ndarray, speed: float, lookahead_min: float, lookahead_time: float,
                          vehicle_length: float) -> float:
    """The steering angle (rad) towards the first point of ``trajectory`` [T, 2] at least the
    lookahead away (``lookahead_min`` metres, or ``lookahead_time`` seconds at ``speed``),
    or towards its last point when none is that far."""
    lookahead = max(lookahead_min, lookahead_time * speed)
    distance = np.hypot(trajectory[:, 0], trajectory[:, 1])
    ahead = np.flatnonzero(distance >= lookahead)
    target = trajectory[ahead[0]] if len(ahead) else trajectory[-1]
    if np.hypot(*target) < 1e-3:
        return 0.0
    alpha = np.arctan2(target[1], target[0])
    curvature = 2 * np.sin(alpha) / max(np.hypot(*target), 1e-3)
    return steering_for_curvature(curvature, vehicle_length)


def steering_for_curvature(curvature: float, length: float) -> float:
    """The steering angle at which highway-env's bicycle model drives an arc of ``curvature``
    (yaw rate = speed * curvature = speed * sin(beta) / (length / 2), tan(steering) = 2 tan(beta))."""
    beta = np.arcsin(np.clip(curvature * length / 2, -1.0, 1.0))
    return float(np.arctan(2 * np.tan(beta)))
