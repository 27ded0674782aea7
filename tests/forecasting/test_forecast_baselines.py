import numpy as np
import pytest

from forecast_helpers import frame_with, straight_track, times
from forecasting.baselines import BaselineConfig, constant_turn_rate, constant_velocity
from forecasting.map_sources import NoMap
from forecasting.samples import extract_samples
from vmn.types import AgentTrack


def circle_track(radius, speed, t):
    omega = speed / radius
    angle = omega * t
    return AgentTrack("c", "car", t, radius * np.sin(angle), radius * (1 - np.cos(angle)), angle,
                      np.full(len(t), speed), 4.5, 1.8, np.ones(len(t), bool))


def sample_of(track):
    ego = straight_track("ego", 0, 0, 0, 0, times(), "ego")
    [sample] = extract_samples([frame_with([ego, track], now=1.0)], NoMap())
    return sample


def test_constant_velocity_is_exact_on_a_straight_line():
    sample = sample_of(straight_track("a", 0, 3, 0.4, 12.0, times()))
    trajs, probs = constant_velocity([sample], 6, 0.1)
    assert trajs.shape == (1, 6, 30, 2)
    np.testing.assert_allclose(trajs[0, 0], sample.future, atol=1e-9)          # scale 1.0 is mode 0
    np.testing.assert_allclose(probs.sum(1), 1.0)
    assert probs[0, 0] == probs[0].max()
    # Modes differ by speed only: every mode stays on the heading line.
    np.testing.assert_allclose(trajs[0, :, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(trajs[0, :, -1, 0], 36.0 * np.array(BaselineConfig().speed_scales), atol=1e-9)


def test_constant_turn_rate_is_exact_on_a_circle():
    sample = sample_of(circle_track(40.0, 10.0, times()))
    ctrv, _ = constant_turn_rate([sample], 6, 0.1)
    cv, _ = constant_velocity([sample], 6, 0.1)
    ctrv_error = np.linalg.norm(ctrv[0, 0, -1] - sample.future[-1])
    cv_error = np.linalg.norm(cv[0, 0, -1] - sample.future[-1])
    assert ctrv_error < 0.5 < cv_error
    # Discretization: our rollout turns after each step, the circle continuously.
    assert ctrv_error < 0.05 * cv_error


def test_too_few_scales_is_an_error():
    sample = sample_of(straight_track("a", 0, 3, 0.0, 12.0, times()))
    with pytest.raises(ValueError, match="need 8 values"):
        constant_velocity([sample], 8, 0.1)
