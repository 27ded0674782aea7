"""Physics baselines: constant velocity (CV) and constant turn rate and velocity (CTRV).

Both read a sample's history in the agent frame and return K trajectories. They
become multi-modal by scaling the estimated speed (CV) or the speed and yaw rate
(CTRV) by fixed factors; the unscaled mode gets the largest probability. These
are the floors printed beside every learned number.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from forecasting.samples import ForecastSample


@dataclass
class BaselineConfig:
    speed_scales: tuple[float, ...] = (1.0, 0.85, 1.15, 0.7, 1.3, 0.5)
    yaw_rate_scales: tuple[float, ...] = (1.0, 0.0, 2.0, -1.0, 1.0, 1.0)   # CTRV, paired with speed_scales
    ctrv_speed_scales: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 0.8, 1.2)
    probability_decay: float = 0.7   # mode i gets weight decay ** i before normalizing


def _motion(sample: ForecastSample, dt: float) -> tuple[float, float, float]:
    """Speed (m/s), heading (rad) and yaw rate (rad/s) at the current step, agent frame."""
    valid = np.flatnonzero(sample.history_valid)
    current = valid[-1]
    if len(valid) < 2:
        return 0.0, 0.0, 0.0
    previous = valid[-2]
    elapsed = (current - previous) * dt
    step = sample.history[current, :2] - sample.history[previous, :2]
    speed = float(np.hypot(*step)) / elapsed
    # Yaw rate over the whole observed history: less noisy than from the last step.
    first = valid[0]
    span = (current - first) * dt
    turn = np.angle(np.exp(1j * (sample.history[current, 2] - sample.history[first, 2])))
    return speed, float(sample.history[current, 2]), float(turn / span) if span > 0 else 0.0


def _rollout(speed: float, heading: float, yaw_rate: float, steps: int, dt: float) -> np.ndarray:
    """[steps, 2] positions from the origin with constant speed and yaw rate."""
    times = np.arange(1, steps + 1) * dt
    headings = heading + yaw_rate * times
    velocity = speed * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    return np.cumsum(velocity * dt, axis=0)


def _probabilities(k: int, decay: float) -> np.ndarray:
    weights = decay ** np.arange(k)
    return weights / weights.sum()


def constant_velocity(samples: Sequence[ForecastSample], k: int, dt: float,
                      config: BaselineConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """-> (trajectories [M, k, F, 2], probabilities [M, k]) in each sample's agent frame."""
    config = BaselineConfig() if config is None else config
    scales = _take(config.speed_scales, k, "speed_scales")
    out = []
    for s in samples:
        speed, heading, _ = _motion(s, dt)
        out.append([_rollout(speed * a, heading, 0.0, len(s.future_timestamps), dt) for a in scales])
    return np.array(out).reshape(len(samples), k, -1, 2), np.tile(_probabilities(k, config.probability_decay),
                                                                    (len(samples), 1))


def constant_turn_rate(samples: Sequence[ForecastSample], k: int, dt: float,
                       config: BaselineConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    config = BaselineConfig() if config is None else config
    speed_scales = _take(config.ctrv_speed_scales, k, "ctrv_speed_scales")
    yaw_scales = _take(config.yaw_rate_scales, k, "yaw_rate_scales")
    out = []
    for s in samples:
        speed, heading, yaw_rate = _motion(s, dt)
        out.append([_rollout(speed * a, heading, yaw_rate * w, len(s.future_timestamps), dt)
                    for a, w in zip(speed_scales, yaw_scales)])
    return np.array(out).reshape(len(samples), k, -1, 2), np.tile(_probabilities(k, config.probability_decay),
                                                                    (len(samples), 1))


def _take(scales: Sequence[float], k: int, name: str) -> tuple[float, ...]:
    if len(scales) < k:
        raise ValueError(f"baseline {name}: need {k} values (one per mode), got {len(scales)}")
    return tuple(scales[:k])


BASELINES = {"cv": constant_velocity, "ctrv": constant_turn_rate}
