import numpy as np
import pytest
import shapely
from highway_env.road.lane import CircularLane

from sim.config import LAYOUTS
from sim.roads import MIN_RADIUS, build_road
from sim.static_map import StaticMap, build_static_map


def _build(layout, seed):
    rng = np.random.default_rng(seed)
    scene = build_road(layout, rng)
    return scene, build_static_map(scene, rng, crossings_per_km=6.0, junction_crossing_prob=1.0,
                                   clutter_per_100m=8.0)


@pytest.mark.slow
@pytest.mark.parametrize("layout", LAYOUTS)
def test_every_layout_builds_a_consistent_map(layout):
    scene, static = _build(layout, 1)
    drivable = static.drivable()
    assert drivable.is_valid and drivable.area > 500.0
    assert static.centerlines and static.dividers and static.boundaries
    # Lane centres lie on the drivable area; clutter does not.
    centres = np.concatenate(static.centerlines)
    assert shapely.contains_xy(drivable.buffer(0.05), centres[:, 0], centres[:, 1]).mean() > 0.99
    if len(static.clutter):
        assert not shapely.contains_xy(drivable, static.clutter[:, 0], static.clutter[:, 1]).any()
    for ring in static.crossings:  # closed rectangles inside the drivable area
        assert np.array_equal(ring[0], ring[-1]) and len(ring) == 5
        polygon = shapely.Polygon(ring)
        assert polygon.difference(drivable).area < 0.05 * polygon.area


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_procedural_road_parameters(seed):
    scene, static = _build("proc_road", seed)
    lanes = scene.network.lanes_list()
    widths = {lane.width_at(0) for lane in lanes}
    assert all(3.0 <= w <= 4.0 for w in widths)
    for lane in lanes:
        if isinstance(lane, CircularLane):
            assert lane.radius >= MIN_RADIUS - 1e-9


def test_junctions_get_crossings_and_junction_boxes_have_no_dividers():
    scene, static = _build("proc_junction", 2)
    assert len(static.crossings) >= 3
    box = shapely.Polygon(scene.junction_areas[0] * [1, -1]).buffer(-0.5)
    for divider in static.dividers:
        assert not shapely.LineString(divider).intersects(box)


def test_roundtrip_through_arrays():
    _, static = _build("proc_roundabout", 0)
    again = StaticMap.from_arrays(static.to_arrays())
    for name in StaticMap.LISTS:
        assert len(getattr(again, name)) == len(getattr(static, name))
        for a, b in zip(getattr(again, name), getattr(static, name)):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(again.paint, static.paint, atol=1e-4)


def test_a_map_built_without_paint_is_the_same_map_but_for_the_paint():
    """The closed loop skips the paint quads where no sensor is rendered; nothing else may change."""
    scene = build_road("proc_road", np.random.default_rng(3))
    painted, bare = (build_static_map(scene, np.random.default_rng(4), 6.0, 1.0, 8.0, paint=paint)
                     for paint in (True, False))
    assert len(painted.paint) and not len(bare.paint)
    for name, value in painted.to_arrays().items():
        if name != "map_paint":
            assert np.array_equal(value, bare.to_arrays()[name]), name
