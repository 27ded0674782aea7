"""Lane connectors through junctions (vmn/lane_connectors.py), on hand-made junctions."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vmn.lane_connectors import ConnectorConfig, connect_lane_ends
from vmn.lanes import LaneConfig, derive_lane_centres
from vmn.types import MapElement, VectorMap


def _centre(*points, score=1.0):
    return MapElement("centerline", np.array(points, dtype=float), score)


def _wall(*points):
    return MapElement("boundary", np.array(points, dtype=float))


def _chord_ends(connector):
    return {tuple(np.round(connector.points[0], 6)), tuple(np.round(connector.points[-1], 6))}


def test_a_lane_broken_by_a_junction_is_joined_straight_through():
    west, east = _centre((-30, 0), (-10, 0)), _centre((10, 0), (30, 0))
    (connector,) = connect_lane_ends([west, east], [])
    assert _chord_ends(connector) == {(-10.0, 0.0), (10.0, 0.0)}
    assert np.allclose(connector.points[:, 1], 0.0)                     # a straight gap stays straight
    assert connector.label == "centerline"
    # 20 m at about 2 m a point, evenly in x (the Bezier's handles are a third of the chord).
    assert len(connector.points) == 11
    assert np.allclose(np.diff(connector.points[:, 0]), 2.0)


def test_a_turn_leaves_and_enters_along_each_lane():
    # East-bound lane ends at x = 0; a north-south lane starts 10 m on and 10 m up.
    approach, exit_lane = _centre((-20, 0), (0, 0)), _centre((10, 10), (10, 30))
    (connector,) = connect_lane_ends([approach, exit_lane], [])
    start, end = connector.points[0], connector.points[-1]
    assert tuple(start) == (0.0, 0.0) and tuple(end) == (10.0, 10.0)
    leaving = connector.points[1] - start
    entering = end - connector.points[-2]
    assert abs(leaving[1]) < 0.3 * leaving[0]                           # leaves heading east
    assert abs(entering[0]) < 0.3 * entering[1]                         # enters heading north


def test_no_connector_between_lanes_side_by_side_or_across_a_road():
    left, right = _centre((-20, 1.75), (0, 1.75)), _centre((-20, -1.75), (0, -1.75))
    assert connect_lane_ends([left, right], []) == []
    # A lane that runs off to the side of the other's end: neither end faces the other.
    assert connect_lane_ends([_centre((-30, 0), (-10, 0)), _centre((-20, 20), (-20, 40))], []) == []


def test_no_sharp_turn_and_no_gap_beyond_reach():
    # The exit lane faces the approach's end, but entering it turns the path by 135 degrees.
    approach = _centre((-20, 0), (0, 0))
    back_lane = _centre((5, 10), (5 - 10 / np.sqrt(2), 10 + 10 / np.sqrt(2)))
    assert connect_lane_ends([approach, back_lane], []) == []
    assert len(connect_lane_ends([approach, back_lane], [], ConnectorConfig(max_turn=150.0))) == 1
    far = ConnectorConfig().max_gap + 1.0
    assert connect_lane_ends([_centre((-20, 0), (0, 0)), _centre((far, 0), (far + 20, 0))], []) == []


def test_a_connector_never_crosses_a_line():
    west, east = _centre((-30, 0), (-10, 0)), _centre((10, 0), (30, 0))
    kerb = _wall((0, -5), (0, 5))
    assert connect_lane_ends([west, east], [kerb]) == []
    assert connect_lane_ends([west, east], [MapElement("divider", np.array([[0.0, -5.0], [0.0, 5.0]]))]) == []
    assert len(connect_lane_ends([west, east], [_wall((0, 2), (0, 5))])) == 1   # a kerb beside the path


def test_each_end_keeps_its_shortest_connectors_and_scores_as_the_weaker_lane():
    approach = _centre((-20, 0), (0, 0), score=0.8)
    exits = [_centre((12, y), (30, y), score=0.5) for y in (-6.0, -2.0, 2.0, 6.0)]
    kept = connect_lane_ends([approach] + exits, [], ConnectorConfig(per_end=2))
    assert len(kept) == 2
    assert {tuple(np.round(c.points[-1], 6)) for c in kept} == {(12.0, -2.0), (12.0, 2.0)}
    assert [c.score for c in kept] == [0.5, 0.5]


def test_too_few_centres_give_no_connector():
    assert connect_lane_ends([], []) == []
    assert connect_lane_ends([_centre((0, 0), (10, 0))], []) == []


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-30, 30), st.floats(-15, 15), st.floats(-np.pi, np.pi), st.floats(3, 20)),
                min_size=2, max_size=6))
def test_connectors_join_two_different_centres_ends_and_keep_the_cap(segments):
    centres = [_centre((x, y), (x + length * np.cos(a), y + length * np.sin(a))) for x, y, a, length in segments]
    config = ConnectorConfig()
    connectors = connect_lane_ends(centres, [], config)
    ends = {}
    for k, centre in enumerate(centres):
        for tip in (centre.points[0], centre.points[-1]):
            ends.setdefault(tuple(np.round(tip, 6)), set()).add(k)
    uses = {}
    for connector in connectors:
        a, b = (tuple(np.round(p, 6)) for p in (connector.points[0], connector.points[-1]))
        assert a in ends and b in ends
        gap = np.linalg.norm(connector.points[-1] - connector.points[0])
        assert config.min_gap < gap <= config.max_gap
        assert np.isfinite(connector.points).all()
        for tip in (a, b):
            uses[tip] = uses.get(tip, 0) + 1
    assert all(count <= config.per_end * len(ends[tip]) for tip, count in uses.items())


def test_derive_lane_centres_connects_only_when_asked():
    # Two-lane roads west and east of a 20 m junction whose kerbs flare away.
    def road(x0, x1):
        return [MapElement("boundary", np.array([[x0, -3.5], [x1, -3.5]])),
                MapElement("divider", np.array([[x0, 0.0], [x1, 0.0]])),
                MapElement("boundary", np.array([[x0, 3.5], [x1, 3.5]]))]
    junction = VectorMap("scene-0000/000000", road(-30, -10) + road(10, 30))
    plain = derive_lane_centres(junction)
    connected = derive_lane_centres(junction, LaneConfig(connect_ends=True))
    assert len(plain) == 4
    assert all(np.array_equal(a.points, b.points) for a, b in zip(connected[:4], plain))
    through = connected[4:]
    # Each of the two lanes runs straight through; a lane may also cross to the other lane.
    straight = [c for c in through if np.ptp(c.points[:, 1]) < 1e-9]
    assert sorted(float(c.points[0, 1]) for c in straight) == pytest.approx([-1.75, 1.75])
    assert all(-10.0 - 1e-9 <= c.points[:, 0].min() and c.points[:, 0].max() <= 10.0 + 1e-9 for c in through)
