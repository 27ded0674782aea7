"""The planner in the ego frame on hand-made maps and forecasts."""
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.closedloop.lane_corridors import lane_centerlines
from sim.closedloop.planner import AgentForecast, PlannerConfig, plan
from vmn.types import MapElement, VectorMap

LANE = 3.5
LIMIT = 15.0


def straight_road(lanes=(-1, 0, 1), shift=0.0, with_centerlines=False):
    """Lanes centred at y = k * LANE + shift; dividers between them, boundaries outside."""
    xs = np.array([-30.0, 30.0])
    edges = [min(lanes) * LANE - LANE / 2 + shift + k * LANE for k in range(len(lanes) + 1)]
    elements = []
    for i, y in enumerate(edges):
        label = "boundary" if i in (0, len(edges) - 1) else "divider"
        elements.append(MapElement(label, np.stack([xs, [y, y]], axis=1)))
    if with_centerlines:
        elements += [MapElement("centerline", np.stack([xs, [k * LANE + shift] * 2], axis=1)) for k in lanes]
    return VectorMap("test/000000", elements)


def stopped_car(x, y=0.0, steps=41):
    return AgentForecast(np.tile([x, y], (steps, 1)), 4.5, 1.9)


def test_centres_are_derived_from_dividers_and_boundaries():
    centres = lane_centerlines(straight_road(), PlannerConfig())
    assert len(centres) == 3
    np.testing.assert_allclose(sorted(c[:, 1].mean() for c in centres), [-LANE, 0.0, LANE], atol=1e-9)
    assert all(c[-1, 0] > c[0, 0] for c in centres)


def test_elements_below_the_planners_score_are_not_lanes():
    """A predicted map's low-score lines (kept for map AP) do not bound lanes; GT scores 1."""
    road = straight_road()
    cfg = PlannerConfig()
    unsure = [MapElement(e.label, e.points, score=cfg.min_element_score / 2) for e in road.elements]
    assert lane_centerlines(VectorMap(road.frame_id, unsure), cfg) == []
    unsure[0] = MapElement(unsure[0].label, unsure[0].points, score=cfg.min_element_score)
    unsure[1] = MapElement(unsure[1].label, unsure[1].points, score=0.9)
    centres = lane_centerlines(VectorMap(road.frame_id, unsure), cfg)
    assert len(centres) == 1 and abs(centres[0][:, 1].mean() + LANE) < 1e-9


def test_free_road_accelerates_along_the_lane():
    result = plan(straight_road(), [], speed=8.0, speed_limit=LIMIT)
    assert result.used_map and result.acceleration > 0 and result.target_speed == LIMIT
    np.testing.assert_allclose(result.trajectory[:, 1], 0.0, atol=1e-6)
    assert abs(result.steering) < 1e-6


@pytest.mark.parametrize("source", ["derived", "centerline", "none"])
def test_brakes_for_a_stopped_car_ahead(source):
    road = None if source == "none" else straight_road(with_centerlines=source == "centerline")
    result = plan(road, [stopped_car(20.0)], speed=10.0, speed_limit=LIMIT)
    assert result.acceleration < -1.0
    assert result.speeds[-1] < 1.0
    assert result.trajectory[:, 0].max() < 20.0 - (4.6 + 4.5) / 2  # stops short of the car
    assert result.used_map == (source != "none")


def test_steers_back_to_the_lane_centre():
    result = plan(straight_road(shift=1.0), [], speed=10.0, speed_limit=LIMIT)  # the lane centre is 1 m left
    assert result.steering > 0.0 and result.offset == 0.0
    np.testing.assert_allclose(result.trajectory[:, 1], 1.0, atol=1e-6)  # the plan runs on the centre line


def test_a_map_without_the_ego_lane_falls_back_to_its_own_heading():
    far_lanes = straight_road(lanes=(3, 4))  # lanes 10 m to the left only
    result = plan(far_lanes, [], speed=10.0, speed_limit=LIMIT, yaw_rate=0.05)
    assert not result.used_map
    assert result.trajectory[-1, 1] > 0  # it keeps turning left with its own yaw rate


@pytest.mark.parametrize("radius", [12.0, 25.0, 80.0])
def test_steering_drives_highway_envs_bicycle_on_the_asked_arc(radius):
    """highway-env turns at speed * sin(beta) / (length / 2): the controller must invert that
    model (a textbook 2.5 m wheelbase would under-steer by half and leave hairpins)."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    from sim.closedloop.pure_pursuit import steering_for_curvature

    vehicle = Vehicle(Road(RoadNetwork.straight_road_network(1, length=1000)), [0.0, 0.0], 0.0, 10.0)
    vehicle.act({"steering": steering_for_curvature(1 / radius, vehicle.LENGTH), "acceleration": 0.0})
    for _ in range(20):
        vehicle.step(0.1)
    # 2 s at 10 m/s on a circle of the radius asked for turns the heading by 20 m / radius.
    assert vehicle.heading == pytest.approx(20.0 / radius, rel=1e-6)


def test_a_lane_cut_into_pieces_still_gives_one_centre_through_the_cut():
    """Maps cut dividers and boundaries where a lane segment ends; the centre derived between
    them must run on past the cut (it used to stop there and leave the planner without a lane)."""
    elements = []
    for y, label in ((-LANE / 2, "boundary"), (LANE / 2, "boundary")):
        elements.append(MapElement(label, np.array([[-20.0, y], [2.0, y]])))
        elements.append(MapElement(label, np.array([[2.3, y], [30.0, y + 3.0]])))   # the next segment
    centres = lane_centerlines(VectorMap("test/000000", elements), PlannerConfig())
    assert len(centres) == 1 and centres[0][:, 0].max() > 25.0
    result = plan(VectorMap("test/000000", elements), [], speed=10.0, speed_limit=LIMIT)
    assert result.used_map and result.trajectory[-1, 0] > 30.0


def test_at_an_on_ramp_gore_the_lane_continues_straight():
    """Where an on-ramp joins (highway-env's merge), the road edge, the ramp's edge (turning
    back at the gore's tip) and the dashed line that follows all meet at one point. The
    lane's right line must continue along the dashed line, not back along the ramp: joined
    the wrong way, the ego's lane centre bent onto the ramp and ran out of road at its end."""
    tip = 20.0
    elements = [MapElement("divider", np.array([[-30.0, LANE / 2], [30.0, LANE / 2]])),
                MapElement("boundary", np.array([[-30.0, -LANE / 2], [tip, -LANE / 2]])),
                MapElement("boundary", np.array([[tip, -LANE / 2], [-30.0, -LANE / 2 - 6.0]])),  # ramp edge
                MapElement("divider", np.array([[tip, -LANE / 2], [30.0, -LANE / 2]])),
                MapElement("boundary", np.array([[-30.0, -LANE / 2 - 10.0], [30.0, -1.5 * LANE]]))]
    result = plan(VectorMap("test/000000", elements), [], speed=15.0, speed_limit=LIMIT)
    assert result.used_map
    path = result.trajectory
    assert np.all(np.diff(path[:, 0]) > 0) and path[-1, 0] > 40.0, "the path must run on past the gore"
    assert np.abs(path[:, 1]).max() < 0.5, "and stay in its lane"


@pytest.mark.parametrize("ramp_first", [True, False])
@pytest.mark.parametrize("heading", [0.0, -0.12])
def test_a_road_edge_that_folds_back_at_a_gore_bounds_only_its_own_lane(ramp_first, heading):
    """A generated road's on-ramp: the main road's right edge and the ramp's left edge are one
    boundary line, out to the gore's tip and back (proc_road, episode seed 737399). Only the side
    the ego's lane touches bounds it: taken whole, the line led the lane centre round the tip and
    back along the ramp, the planner lost its lane for steps at a time and drove off the road."""
    tip = 18.0
    fold = np.array([[-30.0, -LANE / 2 - 8.0], [tip, -LANE / 2], [-30.0, -LANE / 2]])
    elements = [MapElement("boundary", np.array([[-30.0, 1.5 * LANE], [30.0, 1.5 * LANE]])),
                MapElement("divider", np.array([[-30.0, LANE / 2], [30.0, LANE / 2]])),
                MapElement("boundary", fold if ramp_first else fold[::-1]),
                MapElement("divider", np.array([[tip + 0.5, -LANE / 2], [30.0, -LANE / 2]])),
                MapElement("boundary", np.array([[-30.0, -LANE / 2 - 13.0], [30.0, -1.5 * LANE]]))]
    rotation = np.array([[np.cos(heading), np.sin(heading)], [-np.sin(heading), np.cos(heading)]])  # ego yawed
    road = VectorMap("test/000000", [MapElement(e.label, e.points @ rotation) for e in elements])
    centres = lane_centerlines(road, PlannerConfig())
    ego_lane = [c for c in centres if np.hypot(*c[np.argmin(np.hypot(*c.T))]) < 1.0]
    assert len(ego_lane) == 1
    along = ego_lane[0] @ rotation.T        # back in the road's frame
    assert np.all(np.diff(along[:, 0]) > 0) and along[-1, 0] == pytest.approx(tip, abs=2.0)
    np.testing.assert_allclose(along[:, 1], 0.0, atol=1e-6)
    result = plan(road, [], speed=10.0, speed_limit=LIMIT)
    assert result.used_map
    path = result.trajectory @ rotation.T
    assert np.all(np.diff(path[:, 0]) > 0) and path[-1, 0] > 30.0, "the path must run on past the gore"
    assert np.abs(path[:, 1]).max() < 0.1, "and stay in its lane"


def test_the_start_of_a_road_behind_the_ego_does_not_bend_its_lanes():
    """Boundaries are the drivable area's outline: where the road starts inside the map's window,
    its two edges and the line across its start are one line, with two right-angle folds. Each
    lane's centre runs along its own lane (the upper one came out on top of the lower one)."""
    start = -10.0
    elements = [MapElement("boundary", np.array([[30.0, -LANE / 2], [start, -LANE / 2], [start, 1.5 * LANE],
                                                 [30.0, 1.5 * LANE]])),
                MapElement("divider", np.array([[start + 0.5, LANE / 2], [30.0, LANE / 2]]))]
    centres = lane_centerlines(VectorMap("test/000000", elements), PlannerConfig())
    assert len(centres) == 2
    np.testing.assert_allclose(sorted(c[:, 1].mean() for c in centres), [0.0, LANE], atol=1e-9)


def test_a_remembered_lane_carries_the_ego_through_a_map_that_misses_it():
    """A curve seen on an earlier step, then a map without lanes: the planner keeps to the
    remembered lane (curving with it) instead of falling back to its yaw-rate arc; a memory
    the ego has left (here 5 m to its side) is not used."""
    s = np.linspace(-10.0, 60.0, 71)  # as the runner keeps it: from 10 m behind the ego
    radius = 80.0
    curve = np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], axis=1)
    empty = VectorMap("test/000000", [])
    result = plan(empty, [], speed=10.0, speed_limit=LIMIT, yaw_rate=0.0, memory=curve)
    assert result.used_memory and not result.used_map and result.reference is not None
    assert result.trajectory[-1, 1] > 3.0, "follows the remembered curve to the left"
    assert result.steering > 0.0
    away = plan(empty, [], speed=10.0, speed_limit=LIMIT, yaw_rate=0.0, memory=curve + [0.0, 5.0])
    assert not away.used_memory and away.reference is None
    assert abs(away.trajectory[-1, 1]) < 0.5, "without a usable memory: straight on (zero yaw rate)"


def test_proposals_keep_the_whole_footprint_on_the_road():
    """A car is parked half on the left verge of a one-lane road. Passing it 1 m to the right
    would put the ego's right side 0.25 m over the edge of the 3.5 m lane: within the metric's
    0.3 m tolerance, which is kept for the controller's tracking error, so the planner brakes."""
    one_lane = straight_road(lanes=(0,))
    blocker = AgentForecast(np.tile([15.0, 1.5], (41, 1)), 4.5, 1.9)
    result = plan(one_lane, [blocker], speed=10.0, speed_limit=LIMIT)
    assert result.offset != -1.0
    assert result.acceleration < 0.0
    lenient = plan(one_lane, [blocker], speed=10.0, speed_limit=LIMIT, cfg=PlannerConfig(drivable_margin=0.3))
    assert lenient.offset == -1.0  # the check above is the margin's doing


def test_braking_stops_at_standstill_and_never_reverses():
    """At 0.3 m/s with a car 6 m ahead, IDM asks for hard braking; the commanded acceleration
    only takes the speed to zero in one step (highway-env would otherwise drive backwards)."""
    result = plan(straight_road(), [stopped_car(6.0)], speed=0.3, speed_limit=LIMIT)
    step = PlannerConfig().step
    assert -0.3 / step - 1e-9 <= result.acceleration < 0.0
    assert (result.speeds >= 0.0).all()


@settings(max_examples=60, deadline=None)
@given(st.floats(-12, 12), st.floats(-6, 6), st.floats(-np.pi, np.pi), st.floats(0.0, 0.5), st.floats(1.0, 4.0))
def test_leaving_the_drivable_area_is_the_largest_corner_distance_beyond_the_margin(x, y, heading, margin, half):
    """``leaves_drivable`` measures only the corners outside the (prepared) area: the same
    answer as the largest distance of all the footprint's corners, whichever side of the edge."""
    from sim.closedloop.lane_corridors import drivable_area
    from sim.closedloop.scoring import leaves_drivable
    from sim.closedloop.trace import Traces

    times = np.arange(3) * 0.1
    rows = [(x, y, heading), (x + 3.0, -y, heading + 0.5), (0.0, 0.0, 0.0)]
    egos = Traces(times, np.array([[x0 + t * 5 for t in times] for x0, _, _ in rows]),
                  np.array([np.full(3, y0) for _, y0, _ in rows]), np.array([np.full(3, h) for _, _, h in rows]),
                  np.full((3, 3), 5.0), 5.0, 2.0)
    centre = np.array([[-20.0, 0.0], [0.0, 1.0], [20.0, -2.0]])
    area = drivable_area([(centre, half)], PlannerConfig())
    every_corner = [float(np.max(shapely.distance(shapely.points(egos.trace(r).corners().reshape(-1, 2)), area)))
                    for r in range(3)]
    assert leaves_drivable(egos, area, margin).tolist() == [distance > margin for distance in every_corner]
    assert not leaves_drivable(egos, None, margin).any()
    # No drivable area at all (an empty union): every corner leaves it, as the full distance
    # (NaN against an empty geometry) also said.
    assert leaves_drivable(egos, shapely.union_all([]), margin).all()


def walker(x, y, vy, steps=41, step=0.1):
    """A pedestrian at (x, y) walking across the road at ``vy`` m/s (constant-velocity forecast)."""
    t = np.arange(steps) * step
    return AgentForecast(np.stack([np.full(steps, x), y + vy * t], axis=1), 0.6, 0.6, kind="pedestrian")


def test_starting_off_towards_someone_about_to_cross_in_front_brakes_instead():
    """PDM-Closed's emergency brake. The ego waits; a cyclist beside its front, 1.2 m from its
    side, crosses towards it. The IDM rollouts start off and brake only once the cyclist is in
    the corridor, and a stopped ego is never at fault, so every proposal looked fine (walkers
    walked into the ego's front so, episodes 4100243, 4100427; walkers are also yielded to, see
    below). Below emergency_brake_speed a chosen rollout that touches someone, other than from
    behind, within emergency_brake_time brakes instead."""
    cfg = PlannerConfig()
    t = np.arange(41) * 0.1
    cyclist = [AgentForecast(np.stack([np.full(41, 2.0), -2.2 + 1.2 * t], axis=1), 1.8, 0.7)]
    assert plan(straight_road(), cyclist, speed=0.2, speed_limit=LIMIT,
                cfg=PlannerConfig(emergency_brake_speed=0.0)).acceleration > 0   # what it did before
    stop = -0.2 / cfg.step   # to a stop within the step, under max_decel
    assert plan(straight_road(), cyclist, speed=0.2, speed_limit=LIMIT).acceleration == pytest.approx(stop)
    assert plan(straight_road(), [walker(2.0, -2.2, 1.2)], speed=0.2, speed_limit=LIMIT).acceleration == \
        pytest.approx(stop)
    assert plan(straight_road(), cyclist, speed=1.0, speed_limit=LIMIT).acceleration == -cfg.max_decel
    gone = [walker(2.0, 2.2, 1.2)]   # a walker past the lane, walking away
    assert plan(straight_road(), gone, speed=0.2, speed_limit=LIMIT).acceleration > 0
    # Above emergency_brake_speed the proposals' own braking decides.
    fast = plan(straight_road(), cyclist, speed=8.0, speed_limit=LIMIT)
    assert fast.acceleration > -cfg.max_decel
    # A stopped ego stays stopped: the brake never asks for reverse.
    assert plan(straight_road(), cyclist, speed=0.0, speed_limit=LIMIT).acceleration == 0.0
    assert plan(straight_road(), cyclist, speed=0.1, speed_limit=LIMIT).acceleration == pytest.approx(-0.1 / cfg.step)


def test_time_to_contact_counts_contacts_ahead_and_beside_not_from_behind():
    from sim.closedloop.scoring import time_to_contact
    from sim.closedloop.trace import Trace

    times = np.arange(0.0, 2.05, 0.1)
    still = np.zeros_like(times)
    ego = Trace(times, 2.0 * times, still, still, np.full_like(times, 2.0), 5.0, 2.0)   # 2 m/s along x
    ahead = Trace(times, np.full_like(times, 6.0), still, still, still, 1.0, 1.0)      # a 1 m box, still
    # The ego's front (x + 2.5) meets the box's back (5.5) when 2 t + 2.5 = 5.5: t = 1.5 s.
    assert time_to_contact(ego, [ahead]) == pytest.approx(1.5)
    behind = Trace(times, -5.0 + 6.0 * times, still, still, np.full_like(times, 6.0), 5.0, 2.0)
    assert time_to_contact(ego, [behind]) == np.inf   # it runs into the ego's back
    assert time_to_contact(ego, []) == np.inf


def test_the_ego_yields_to_a_walker_about_to_step_onto_its_lane():
    """A walker 4 m beside the lane, 20 m ahead, walking towards it: the rollouts treat it as
    standing where it will step into the corridor, so the ego brakes now (it drove on until the
    walker was in front of it, episode 5300011); walking away, it is no reason to brake."""
    coming = plan(straight_road(), [walker(20.0, -4.0, 1.3)], speed=10.0, speed_limit=LIMIT)
    assert coming.acceleration < 0 and coming.speeds[-1] < 1.0
    assert coming.trajectory[-1, 0] < 20.0 - (5.0 + 0.6) / 2
    going = plan(straight_road(), [walker(20.0, 4.0, 1.3)], speed=10.0, speed_limit=LIMIT)
    assert going.acceleration > 0


def test_a_faster_car_just_ahead_does_not_hide_a_stopped_car_beyond_it():
    """A car 15 m ahead at 16 m/s, half in the ego's lane, and a stopped car 9 m beyond it: the
    ego brakes as it would for the stopped car alone (taking the nearest as the only leader, it
    accelerated, episode 7500223)."""
    times = np.arange(41) * 0.1
    faster = AgentForecast(np.stack([15.0 + 16.0 * times, np.full_like(times, 1.5)], axis=1), 4.5, 1.9)
    both = plan(straight_road(), [faster, stopped_car(24.0)], speed=10.0, speed_limit=LIMIT)
    alone = plan(straight_road(), [stopped_car(24.0)], speed=10.0, speed_limit=LIMIT)
    assert both.acceleration < 0.0
    assert both.acceleration == pytest.approx(alone.acceleration)
    assert both.trajectory[:, 0].max() < 24.0 - (5.0 + 4.5) / 2


def test_proposals_keep_a_clearance_from_every_forecast_box():
    """A rollout passing a car 0.2 m apart touches it once the car's box is grown by the
    planner's clearance (0.3 m): the rollout follows its path exactly, the ego does not
    (episode 8600355 grazed a car it had planned to pass 0.25 m apart)."""
    from sim.closedloop.metrics import ScoreConfig
    from sim.closedloop.planner import _agent_trace
    from sim.closedloop.scoring import proposal_scores
    from sim.closedloop.trace import Traces

    times = np.arange(41) * 0.1
    ego = Traces(times, 10.0 * times[None], np.zeros((1, 41)), np.zeros((1, 41)), np.full((1, 41), 10.0), 5.0, 2.0)
    beside = AgentForecast(np.stack([2.0 + 10.0 * times, np.full_like(times, -2.15)], axis=1), 4.5, 1.9)
    scored = [proposal_scores(ego, [_agent_trace(beside, times, clearance)], None, np.ones(1), 0.0, ScoreConfig())[0]
              for clearance in (0.0, PlannerConfig().clearance)]
    assert scored[0] > 0.5 and scored[1] == 0.0
