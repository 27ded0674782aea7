import numpy as np
import pytest

from sim.roads import build_road
from sim.static_map import build_static_map
from sim.traffic import SIZES, simulate

SETTINGS = dict(warmup_s=1.0, duration_s=6.0, hz=10.0, substeps=1, spacing=(12.0, 35.0), truck_fraction=0.2,
                van_fraction=0.2, pedestrian_rate=6.0)


def _record(layout, seed=0, **overrides):
    rng = np.random.default_rng(seed)
    scene = build_road(layout, rng)
    static = build_static_map(scene, rng, 6.0, 1.0, 0.0)
    return simulate(scene, static, rng, **{**SETTINGS, **overrides}), static


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["proc_road", "proc_junction", "highway"])
def test_recording_is_10hz_with_ego_first_and_plausible_agents(layout):
    rec, _ = _record(layout)
    np.testing.assert_allclose(np.diff(rec.timestamps), 0.1)
    assert rec.track_ids[0] == "ego" and rec.agent_types[0] == "ego"
    assert len(set(rec.track_ids)) == len(rec.track_ids)
    assert {"car"} <= set(rec.agent_types) <= {"ego", "car", "van", "truck", "pedestrian"}
    for kind, length, width in zip(rec.agent_types, rec.length, rec.width):
        (l0, l1), (w0, w1), _ = SIZES[kind]
        assert l0 <= length <= l1 and w0 <= width <= w1
    # Vehicles move at road speeds, steps between valid samples are consistent with the speed.
    moving = rec.valid[:, 1:] & rec.valid[:, :-1]
    step = np.hypot(np.diff(rec.x, axis=1), np.diff(rec.y, axis=1))[moving]
    speed = rec.speed[:, 1:][moving]
    assert np.percentile(np.abs(step - speed * 0.1), 95) < 0.5
    # Dense enough: the 60 x 30 m window around the ego usually holds several agents.
    counts = []
    for k in range(len(rec.timestamps)):
        c, s = np.cos(rec.heading[0, k]), np.sin(rec.heading[0, k])
        dx, dy = rec.x[:, k] - rec.x[0, k], rec.y[:, k] - rec.y[0, k]
        local_x, local_y = c * dx + s * dy, -s * dx + c * dy
        counts.append(int((rec.valid[:, k] & (np.abs(local_x) <= 30) & (np.abs(local_y) <= 15)).sum()) - 1)
    assert np.median(counts) >= 2


@pytest.mark.slow
def test_pedestrians_walk_across_crossings():
    rec, static = _record("proc_junction", seed=1, duration_s=12.0, pedestrian_rate=12.0)
    walkers = [i for i, t in enumerate(rec.agent_types) if t == "pedestrian"]
    assert walkers
    import shapely
    crossings = shapely.MultiPolygon([shapely.Polygon(r) for r in static.crossings]).buffer(2.0)
    for i in walkers:
        valid = rec.valid[i]
        points = np.stack([rec.x[i, valid], rec.y[i, valid]], axis=1)
        assert shapely.contains_xy(crossings, points[:, 0], points[:, 1]).all()
        assert np.all(rec.speed[i, valid] <= 1.6 + 1e-9)


@pytest.mark.slow
def test_crashed_tracks_are_invalid_from_the_crash_on():
    rec, _ = _record("proc_junction", seed=3, duration_s=12.0)
    for i in np.flatnonzero(rec.crashed):
        valid = np.flatnonzero(rec.valid[i])
        if len(valid):
            assert not rec.valid[i, valid[-1] + 1:].any()


@pytest.mark.slow
def test_fast_roads_give_the_stock_highway_env_result():
    fast, _ = _record("proc_road", seed=2)
    stock, _ = _record("proc_road", seed=2, fast=False)
    assert fast.track_ids == stock.track_ids
    np.testing.assert_array_equal(fast.valid, stock.valid)
    np.testing.assert_array_equal(fast.x, stock.x)
    np.testing.assert_array_equal(fast.heading, stock.heading)


@pytest.mark.slow
def test_same_seed_same_traffic():
    a, _ = _record("proc_roundabout", seed=4)
    b, _ = _record("proc_roundabout", seed=4)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.track_ids == b.track_ids
