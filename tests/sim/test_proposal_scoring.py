"""The planner's proposal scoring: every rollout of a batch (``Traces``) scored as its own ``Trace``."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.closedloop.metrics import ScoreConfig, comfort_within, min_time_to_collision
from sim.closedloop.scoring import collides_within, within_reach
from sim.closedloop.trace import Trace, Traces

TIMES = np.arange(0.0, 4.05, 0.1)


def random_agent(rng):
    x0, y0, heading = rng.uniform(-15, 25), rng.uniform(-6, 6), rng.uniform(-np.pi, np.pi)
    speed = 0.0 if rng.random() < 0.2 else rng.uniform(0, 15)
    return Trace(TIMES, x0 + np.cos(heading) * speed * TIMES, y0 + np.sin(heading) * speed * TIMES,
                 np.full_like(TIMES, heading), np.full_like(TIMES, speed), rng.uniform(0.5, 6), rng.uniform(0.5, 2.5),
                 valid=rng.random(len(TIMES)) < 0.9)


def random_rollouts(rng, rows: int) -> Traces:
    """Rollouts like the planner's: from the ego, along a gently curving path at varying speed."""
    speed = np.clip(rng.uniform(0, 15, (rows, 1)) + np.cumsum(rng.normal(0, 0.5, (rows, len(TIMES))), axis=1), 0, None)
    speed[rng.random(rows) < 0.2] = 0.0                                      # some stand still
    heading = rng.uniform(-0.3, 0.3, (rows, 1)) + np.cumsum(rng.normal(0, 0.02, (rows, len(TIMES))), axis=1)
    x = np.cumsum(np.cos(heading) * speed * 0.1, axis=1)
    y = rng.uniform(-2, 2, (rows, 1)) + np.cumsum(np.sin(heading) * speed * 0.1, axis=1)
    return Traces(TIMES, x, y, heading, speed, 5.0, 2.0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.floats(0.05, 1.2))
def test_collides_within_is_each_rollouts_min_time_to_collision_below_the_bound(seed, seconds):
    """The planner's shortcut gives the answer of the full time-to-collision series of each
    rollout, on random encounters (agents crossing, following and oncoming, some stopped), both
    among all agents and among those within the rollout's reach alone."""
    rng = np.random.default_rng(seed)
    egos = random_rollouts(rng, 6)
    agents = [random_agent(rng) for _ in range(rng.integers(0, 5))]
    cfg = ScoreConfig()
    expected = [bool(min_time_to_collision(egos.trace(r), agents, cfg).min() < seconds) for r in range(len(egos))]
    every = np.ones((len(egos), len(agents), len(TIMES)), dtype=bool)
    assert collides_within(egos, agents, every, seconds, cfg).tolist() == expected
    assert collides_within(egos, agents, within_reach(egos, agents, cfg), seconds, cfg).tolist() == expected


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_a_batchs_boxes_and_comfort_are_each_rows_own_to_the_bit(seed):
    rng = np.random.default_rng(seed)
    egos = random_rollouts(rng, 5)
    horizons = np.arange(0.0, 1.0, 0.1)
    for r in range(len(egos)):
        row = egos.trace(r)
        assert np.array_equal(egos.corners()[r], row.corners())
        assert np.array_equal(egos.projected(horizons)[r], row.projected(horizons))
        assert comfort_within(egos, ScoreConfig())[r] == comfort_within(row, ScoreConfig())
