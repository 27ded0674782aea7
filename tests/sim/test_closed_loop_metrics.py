"""Closed-loop metrics on hand-made traces."""
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import savgol_filter

from sim.closedloop.metrics import ScoreConfig, closed_loop_score, comfort_terms, min_time_to_collision
from sim.closedloop.trace import Trace, box_corners, boxes_overlap

DT = 0.1
ROAD = shapely.box(-10, -4, 500, 4)          # a straight road, 8 m wide, along +x
ROUTE = np.array([[-10.0, 0.0], [500.0, 0.0]])
LIMIT = 15.0


def drive(speeds, y=0.0, heading=0.0, x0=0.0, length=4.5, width=2.0, kind="vehicle"):
    speeds = np.broadcast_to(np.asarray(speeds, dtype=float), (50,)) if np.ndim(speeds) == 0 else np.asarray(speeds)
    t = np.arange(len(speeds)) * DT
    x = x0 + np.concatenate([[0.0], np.cumsum(speeds[:-1] * DT)]) * np.cos(heading)
    ys = np.broadcast_to(np.asarray(y, dtype=float), t.shape)
    return Trace(t, x, ys, np.full_like(t, heading), speeds, length, width, kind=kind)


def score(ego, agents=(), reference=50.0):
    return closed_loop_score(ego, list(agents), ROAD, ROUTE, reference, LIMIT)


def test_a_clean_drive_scores_one():
    result = score(drive(10.0))  # 10 m/s for 5 s: 49 m of the 50 m reference
    assert result["at_fault_collisions"] == 0 and result["drivable_area_compliance"] == 1.0
    assert result["progress"] == pytest.approx(0.98)
    assert result["score"] == pytest.approx((5 * 1 + 5 * 0.98 + 4 * 1 + 2 * 1) / 16)


def test_leaving_the_road_zeroes_the_score():
    ego = drive(10.0, y=np.linspace(0.0, 6.0, 50))
    ego.heading = np.full(50, np.arctan2(6.0, 49.0))
    result = score(ego)
    assert result["drivable_area_compliance"] == 0.0 and result["score"] == 0.0
    assert result["max_outside_drivable"] > 2.0 and result["off_road_time"] > 0.5
    # Within the 0.3 m tolerance is compliant: the footprint edge 0.2 m outside.
    assert score(drive(10.0, y=3.2))["drivable_area_compliance"] == 1.0


def test_rear_ending_a_stopped_car_is_an_at_fault_collision():
    stopped = drive(np.zeros(50), x0=30.0)
    result = score(drive(10.0), [stopped])
    assert result["at_fault_collisions"] == 1 and result["score"] == 0.0
    assert result["collisions_per_km"] > 0 and result["min_ttc"] < 0.95 and result["ttc"] == 0.0


def test_a_crash_the_simulator_foresaw_one_step_early_is_counted():
    """highway-env marks a crash where two boxes moved on one step at constant velocity would
    overlap, and pushes them apart: the episode ends with boxes that never touched (merge,
    episode seeds 737377 and 737421: the ego into a car merging from the ramp). The score counts
    that collision, and judges fault on the boxes the simulator foresaw."""
    t = np.arange(3) * DT
    def car(x, speed):
        return Trace(t, np.array(x), np.zeros(3), np.zeros(3), np.full(3, speed), 4.5, 2.0)
    # 20 m/s 1 m behind a car at 5 m/s: one step on, at constant velocity, they overlap by 0.5 m.
    fast, slow = car([0.0, 2.0, 3.4], 20.0), car([6.0, 7.5, 8.1], 5.0)   # the last step pushed apart
    assert not boxes_overlap(fast.corners(), slow.corners()).any()
    assert closed_loop_score(fast, [slow], ROAD, ROUTE, 50.0, LIMIT)["at_fault_collisions"] == 0
    result = closed_loop_score(fast, [slow], ROAD, ROUTE, 50.0, LIMIT, crashed=True)
    assert result["at_fault_collisions"] == 1 and result["score"] == 0.0
    # Hit from behind, the ego is not at fault however the episode ended.
    assert closed_loop_score(slow, [fast], ROAD, ROUTE, 50.0, LIMIT, crashed=True)["at_fault_collisions"] == 0


def test_a_crash_highway_env_ends_an_episode_on_is_counted_though_the_boxes_never_touch():
    """A car cutting in at 15 m/s 5 m ahead of an ego braking from 25 m/s: highway-env foresees the
    collision, pushes the two apart and ends the ego's run, and no recorded step has their boxes
    touching."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(3, length=1000))
    ego, cut_in = Vehicle(road, [0.0, 4.0], 0.0, 25.0), Vehicle(road, [10.0, 6.5], -0.2, 15.0)  # y down
    road.vehicles = [ego, cut_in]
    states = {id(v): [] for v in road.vehicles}
    for _ in range(40):
        for v in road.vehicles:   # as the closed loop records them: y up
            states[id(v)].append((v.position[0], -v.position[1], -v.heading, v.speed))
        if ego.crashed:
            break
        ego.act({"steering": 0.0, "acceleration": -5.0})
        cut_in.act({"steering": 0.0, "acceleration": 0.0})
        road.step(DT)
    assert ego.crashed
    t = np.arange(len(states[id(ego)])) * DT
    ego_trace, other = (Trace(t, *np.array(states[id(v)]).T, v.LENGTH, v.WIDTH) for v in (ego, cut_in))
    assert not boxes_overlap(ego_trace.corners(), other.corners()).any()
    assert closed_loop_score(ego_trace, [other], ROAD, ROUTE, 50.0, LIMIT)["at_fault_collisions"] == 0
    result = closed_loop_score(ego_trace, [other], ROAD, ROUTE, 50.0, LIMIT, crashed=True)
    assert result["at_fault_collisions"] == 1 and result["no_at_fault_collisions"] == 0.0


def test_being_rear_ended_while_stopped_is_not_at_fault():
    follower = drive(10.0, x0=-40.0)
    ego = drive(np.zeros(50))
    result = closed_loop_score(ego, [follower], ROAD, ROUTE, 50.0, LIMIT)
    assert result["at_fault_collisions"] == 0 and result["no_at_fault_collisions"] == 1.0
    assert result["making_progress"] == 0.0  # but a stalled ego makes no progress


def test_hitting_a_static_object_halves_the_score():
    cone = drive(np.zeros(50), x0=30.0, length=0.5, width=0.5, kind="static")
    result = score(drive(10.0), [cone])
    assert result["no_at_fault_collisions"] == 0.5


def test_a_stall_scores_zero():
    result = score(drive(np.full(50, 0.5)))
    assert result["making_progress"] == 0.0 and result["score"] == 0.0


def test_driving_backwards_violates_direction():
    ego = drive(np.full(50, -8.0), x0=100.0)
    assert score(ego)["driving_direction_compliance"] == 0.0
    slow_reverse = drive(np.full(50, -3.0), x0=100.0)  # 3 m per second backwards: minor
    assert score(slow_reverse)["driving_direction_compliance"] == 0.5


def test_speeding_and_harsh_braking_cost_their_terms():
    assert score(drive(LIMIT + 2.23))["speed_limit"] == pytest.approx(0.0, abs=1e-9)
    assert score(drive(LIMIT + 1.0))["speed_limit"] == pytest.approx(1 - 1 / 2.23)
    braking = np.clip(15.0 - 8.0 * np.arange(50) * DT, 0, None)  # -8 m/s^2
    assert comfort_terms(drive(braking))["lon_accel"].min() == pytest.approx(-8.0, abs=1e-6)
    assert score(drive(braking), reference=10.0)["comfort"] == 0.0
    assert ScoreConfig().weights == {"ttc": 5.0, "progress": 5.0, "speed_limit": 4.0, "comfort": 2.0}


def test_bad_reference_progress_is_refused():
    with pytest.raises(ValueError, match="reference_progress"):
        score(drive(10.0), reference=0.0)


boxes = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-np.pi, np.pi),
                  st.floats(0.5, 6.0), st.floats(0.5, 3.0))


@settings(max_examples=300, deadline=None)
@given(boxes, boxes)
def test_box_overlap_agrees_with_shapely(first, second):
    corners = [box_corners(np.array(x), np.array(y), np.array(h), length, width)
               for x, y, h, length, width in (first, second)]
    a, b = (shapely.Polygon(c) for c in corners)
    if abs(a.distance(b)) < 1e-7 and a.intersection(b).area < 1e-7:
        return  # touching within rounding: either answer is right
    assert bool(boxes_overlap(*corners)) == a.intersects(b)


def test_time_to_collision_matches_shapely_projection():
    """The vectorised TTC against a direct shapely check at every horizon: an ego closing at
    4 m/s on a slower car ahead, a car in the next lane and a car behind that do not count."""
    ego = drive(np.linspace(12.0, 8.0, 50))
    others = [drive(8.0, x0=25.0), drive(12.0, y=3.5, x0=5.0), drive(14.0, x0=-9.0)]
    cfg = ScoreConfig()
    expected = np.full(50, np.inf)
    for t in range(50):
        for h in np.arange(0.0, cfg.ttc_horizon + 1e-9, cfg.ttc_step)[::-1]:
            def box(trace):
                x = trace.x[t] + np.cos(trace.heading[t]) * trace.speed[t] * h
                y = trace.y[t] + np.sin(trace.heading[t]) * trace.speed[t] * h
                return shapely.Polygon(box_corners(np.array(x), np.array(y), np.array(trace.heading[t]),
                                                   trace.length, trace.width))
            if any(box(ego).intersects(box(o)) and o.x[t] > ego.x[t] for o in others):
                expected[t] = h
    ttc = min_time_to_collision(ego, others, cfg)
    assert np.isfinite(ttc).any() and np.isinf(ttc).any()
    np.testing.assert_allclose(ttc, expected)


def test_comfort_derivatives_are_savitzky_golay():
    ego = drive(10.0 + np.sin(np.arange(50) * 0.3))
    expected = savgol_filter(ego.speed, 15, 2, deriv=2, delta=DT, mode="mirror")
    np.testing.assert_allclose(comfort_terms(ego)["lon_jerk"], expected, atol=1e-9)


TWO_LANES = [shapely.box(-10, -4, 500, 0), shapely.box(-10, 0, 500, 4)]   # lane areas: right, left


def test_collision_types_follow_nuplans_order():
    """Golden cases of nuPlan's types: a stopped ego, a stopped other, hit from behind, the other
    across the ego's front edge, else a side collision."""
    from sim.closedloop.metrics import collision_type

    cfg = ScoreConfig()
    ego = box_corners(np.array(0.0), np.array(0.0), np.array(0.0), 4.0, 2.0)   # front edge at x = 2

    def kind(other_x, other_y, ego_speed=5.0, other_speed=5.0):
        other = box_corners(np.array(other_x), np.array(other_y), np.array(0.0), 4.0, 2.0)
        overlap = shapely.intersection(shapely.Polygon(ego), shapely.Polygon(other))
        return collision_type(shapely.centroid(overlap), (0.0, 0.0), ego, ego_speed, 0.0, 4.0, other, other_speed,
                              cfg)

    assert kind(3.5, 0.0, ego_speed=0.0) == "stopped_ego"
    assert kind(3.5, 0.0, other_speed=0.0) == "stopped_track"
    assert kind(-3.5, 0.0) == "active_rear"
    assert kind(3.5, 0.5) == "active_front"
    assert kind(-1.0, 1.8) == "active_lateral"
    assert kind(0.5, 1.8) == "active_front"   # beside, but across the front corner: nuPlan's front


def test_a_car_swerving_into_the_side_of_an_ego_that_keeps_its_lane_is_not_the_egos_fault():
    """nuPlan: a side collision is the ego's fault only when it is not within one lane (fresh
    seed 8600303, a car at the end of an acceleration lane swerved across two lanes into the
    ego's side). Without lane areas every side collision counts, as the planner reads them."""
    ego = drive(10.0, y=-2.0)
    swerving = drive(10.0, y=np.linspace(-7.0, -1.0, 50), x0=-1.5)
    keeping = closed_loop_score(ego, [swerving], ROAD, ROUTE, 50.0, LIMIT, lane_areas=TWO_LANES)
    assert keeping["at_fault_collisions"] == 0 and keeping["other_collisions"] == 1
    assert keeping["no_at_fault_collisions"] == 1.0
    unknown = closed_loop_score(ego, [swerving], ROAD, ROUTE, 50.0, LIMIT)
    assert unknown["at_fault_collisions"] == 1 and unknown["other_collisions"] == 0
    straddling = drive(10.0, y=-0.5)   # over the lane line: changing lanes
    beside = drive(10.0, y=np.linspace(-6.0, -0.5, 50), x0=-1.5)
    changing = closed_loop_score(straddling, [beside], ROAD, ROUTE, 50.0, LIMIT, lane_areas=TWO_LANES)
    assert changing["at_fault_collisions"] == 1 and changing["no_at_fault_collisions"] == 0.0


def test_lane_areas_join_a_lane_to_the_lane_it_continues_into_and_not_to_its_neighbour():
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import RoadNetwork

    from sim.closedloop.scenes import lane_areas
    from sim.roads import RoadScene
    from sim.static_map import build_static_map

    network = RoadNetwork()
    for start, end, x0, x1 in (("a", "b", 0.0, 50.0), ("b", "c", 50.0, 100.0)):
        for y in (0.0, 4.0):   # highway-env's y points down: the second lane is the right one
            network.add_lane(start, end, StraightLane([x0, y], [x1, y], width=4.0))
    static = build_static_map(RoadScene("test", network, 20.0), np.random.default_rng(0), 0.0, 0.0, 0.0)
    areas = lane_areas(network, static)
    across_join = shapely.Polygon(box_corners(np.array(50.0), np.array(0.0), np.array(0.0), 5.0, 2.0))
    across_lanes = shapely.Polygon(box_corners(np.array(25.0), np.array(-2.0), np.array(0.0), 5.0, 2.0))
    assert len(areas) == 4 and sum(shapely.contains(a, across_join) for a in areas) == 2
    assert not any(shapely.contains(a, across_lanes) for a in areas)


def test_a_traces_kept_boxes_follow_its_fields():
    ego = drive(10.0)
    before = ego.corners().copy()
    with pytest.raises(ValueError):
        ego.x[0] = 5.0                    # read-only: a kept box cannot go stale
    ego.heading = np.full(50, 0.5)        # a field set anew drops the kept boxes
    assert not np.allclose(ego.corners(), before)
    assert ego.corners() is ego.corners()
