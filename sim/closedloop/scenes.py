"""The scenes ``MapClosedLoopEnv`` drives in: highway-env's stock tasks or the suite's
procedural roads (``sim/roads.py``) with traffic, the ego swapped for a kinematic vehicle that
``ContinuousAction`` drives, the pedestrians walking over a procedural road's crossings, and
what an episode's score measures the ego against (its route, and the progress an IDM driver
makes in the same scene).

Everything a scene draws comes from the episode's seed, so a seed gives the same episode.
highway-env's frame has y pointing down; the routes returned here are in the suite's world
frame (y up).
"""
from __future__ import annotations

import dataclasses
import hashlib
import warnings
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
import shapely

from sim.roads import RoadScene

if TYPE_CHECKING:
    from sim.closedloop.env import ClosedLoopConfig

#: highway-env's stock tasks the loop drives in, with their speed limits (m/s).
STOCK_SCENARIOS = {"highway": ("highway-v0", 30.0), "merge": ("merge-v0", 30.0), "racetrack": ("racetrack-v0", 10.0)}
#: The suite's procedural layouts (``sim/roads.py``; each generated road brings its speed limit),
#: with mid-block crossings and pedestrians walking over them.
PROCEDURAL_SCENARIOS = ("proc_road",)
SCENARIOS = (*STOCK_SCENARIOS, *PROCEDURAL_SCENARIOS)
PROCEDURAL_TRAFFIC_RADIUS = 250.0   # m around the ego's start where procedural roads get traffic
PROCEDURAL_GAP = (25.0, 60.0)       # m between vehicles placed on a procedural lane
ROUTE_LENGTH = 1500.0               # m of the ego's lane chain kept as its route
# m/s^2 the ego may brake and accelerate with: a car's full braking on a dry road, beyond the
# 5-6 m/s^2 highway-env's IDM cars brake with (ContinuousAction's default, +-5, left the ego
# unable to stop behind a leader braking harder: fresh seed 7500136).
EGO_ACCELERATION_RANGE = (-8.0, 8.0)
#: ``ClosedLoopConfig`` fields that choose the map the planner sees; the scene and its IDM
#: reference drive read none of them.
MAP_UNDER_TEST = ("map_source", "perturbation", "strength", "perturbation_draws", "map_classes", "perception_every")
_REFERENCE_PROGRESS: dict[str, float] = {}   # idm_reference_progress's drives in this process


def make_highway(scenario: str, config: ClosedLoopConfig, seed: int):
    """The scenario after its own reset, with the ego swapped for a plain kinematic vehicle
    driven by ``ContinuousAction`` (some stock tasks cannot reset with continuous actions);
    returns ``(env, RoadScene)``. A procedural scenario is highway-v0 with its road replaced."""
    import highway_env  # noqa: F401  (registers the environments)
    from highway_env.envs.common.action import ContinuousAction
    from highway_env.vehicle.kinematics import Vehicle

    procedural = scenario in PROCEDURAL_SCENARIOS
    env_id = "highway-v0" if procedural else STOCK_SCENARIOS[scenario][0]
    settings = {"simulation_frequency": int(config.hz), "policy_frequency": int(config.hz),
                "duration": config.duration_s + 1.0, "offscreen_rendering": True}
    if scenario == "highway":
        settings.update(lanes_count=config.lanes, vehicles_count=config.vehicles_count,
                        vehicles_density=config.vehicles_density)
    if procedural:
        settings.update(lanes_count=1, vehicles_count=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id, config=settings)
        env.reset(seed=seed)
    inner = env.unwrapped
    if procedural:
        scene = _procedural_road(inner, scenario, config, np.random.default_rng(seed))
    else:
        scene = RoadScene(scenario, inner.road.network, STOCK_SCENARIOS[scenario][1])
        _connect_segments(inner)
    old = inner.vehicle
    ego = Vehicle(inner.road, old.position, old.heading, old.speed)
    inner.road.vehicles[inner.road.vehicles.index(old)] = ego
    inner.controlled_vehicles = [ego]
    inner.action_type = ContinuousAction(inner, longitudinal=True, lateral=True,
                                         acceleration_range=EGO_ACCELERATION_RANGE)
    inner.action_type.controlled_vehicle = ego
    return env, scene


def _connect_segments(inner) -> None:
    """A stock task's road, vehicles and objects kept, its neighbour search made ConnectedRoad's.

    merge-v0's ramp lane runs beside the main road from where the main lanes' segment ends, 230 m
    in: a ramp car starting its merge there did not see the ego still on the previous segment
    (highway-env looks one car length across a join), 18 m behind it, and MOBIL let it cut in
    with the ego closing at 10 m/s (fresh seeds 4100000 + 500: 24 of 125 merge episodes ended at
    step 78-80 on the ego running into such a car)."""
    from sim.highway_env_roads import ConnectedRoad

    old = inner.road
    road = ConnectedRoad(network=old.network, vehicles=old.vehicles, road_objects=old.objects,
                         np_random=old.np_random, record_history=old.record_history)
    for thing in road.vehicles + road.objects:
        thing.road = road
    inner.road = road


def _procedural_road(inner, layout: str, config: ClosedLoopConfig, rng: np.random.Generator) -> RoadScene:
    """Replace highway-v0's road with a generated one: the ego on a through lane of its first piece,
    up to ``vehicles_count`` IDM/MOBIL vehicles on the lanes around it, routed like the
    dataset's traffic."""
    from highway_env.vehicle.behavior import IDMVehicle

    from sim.highway_env_roads import ConnectedRoad
    from sim.roads import build_road

    scene = build_road(layout, rng)
    network = scene.network
    # Neighbours are looked for on the lane segments joined to a vehicle's own too: a generated
    # road is many short segments, and MOBIL's safety check otherwise misses a follower still on
    # the previous segment, so a vehicle just past a segment's start changes lanes in front of a
    # car a few metres behind it (it cut in 3 m ahead of the ego closing at 7.7 m/s; episode
    # 737407). Not highway-env's own option: it joins segments by lane index (ConnectedRoad).
    road = ConnectedRoad(network=network, np_random=inner.np_random, record_history=False)
    inner.road = road
    lanes = [(a, b, i) for a, targets in network.graph.items() for b, ls in targets.items() for i in range(len(ls))]
    lane = network.get_lane(("f0", "f1", int(rng.integers(through_lanes(network)))))
    start = 10.0
    ego = IDMVehicle(road, lane.position(start, 0.0), lane.heading_at(start), 0.8 * scene.speed_limit)
    road.vehicles.append(ego)
    inner.controlled_vehicles = [ego]
    places = []
    for index in lanes:
        other = network.get_lane(index)
        s = float(rng.uniform(0.0, PROCEDURAL_GAP[1]))
        while s < other.length - 5.0:
            distance = float(np.linalg.norm(other.position(s, 0.0) - ego.position))
            if 15.0 < distance < PROCEDURAL_TRAFFIC_RADIUS:
                places.append((index, s))
            s += float(rng.uniform(*PROCEDURAL_GAP))
    for k in rng.permutation(len(places))[:config.vehicles_count]:
        index, s = places[k]
        other = network.get_lane(index)
        vehicle = IDMVehicle(road, other.position(s, 0.0), other.heading_at(s),
                             scene.speed_limit * float(rng.uniform(0.6, 0.9)))
        vehicle.randomize_behavior()
        if scene.destinations:
            vehicle.plan_route_to(scene.destinations[int(rng.integers(len(scene.destinations)))])
        road.vehicles.append(vehicle)
    return scene


def through_lanes(network) -> int:
    """How many of the road's forward lanes (numbered from the left, ``f0 -> f1 -> ...``) run
    to its end. The ego starts on one of them: like PDM-Closed, the planner follows its lane
    and does not change lanes when that lane ends at a lane drop or an on-ramp's merge."""
    counts, k = [], 0
    while f"f{k + 1}" in network.graph.get(f"f{k}", {}):
        counts.append(len(network.graph[f"f{k}"][f"f{k + 1}"]))
        k += 1
    return min(counts)


class Walkers:
    """Pedestrians crossing the static map's crosswalks (none on stock scenarios), as road
    objects the ego can hit; their own seeded draws, so they do not change the traffic."""

    def __init__(self, static, config: ClosedLoopConfig, seed: int):
        from sim.traffic import crossing_axis

        self.crossings = [crossing_axis(ring) for ring in static.crossings]
        self.probability = config.pedestrians_per_crossing_min / 60.0 / config.hz
        self.rng = np.random.default_rng([seed, 1])
        self.walking: list = []
        self.counter = {"ped": 0}

    def step(self, road, ego, dt: float) -> None:
        from sim.traffic import new_pedestrians, walk

        if not self.crossings:
            return
        self.walking = walk(road, self.walking, dt)
        for pedestrian in new_pedestrians(road, self.crossings, ego, self.rng, self.probability, self.counter):
            if not ego_could_stop_for(ego, pedestrian.position):
                continue   # it waits at the kerb; the crossing draws again at the next step
            self.walking.append(pedestrian)
            road.objects.append(pedestrian)


#: m/s^2: a walker steps onto a crossing only where the ego, approaching, could stop before it
#: braking this hard (gap acceptance). Without it a walker appeared at the kerb 32 m ahead of an ego
#: at 17 m/s, which needs 30 m to stop at the 5 m/s^2 highway-env allows (fresh seeds 5300000 +
#: 500, episode 5300011). The dataset's traffic is unchanged: its walkers are not the planner's test.
WALKER_GAP_DECEL = 3.0
WALKER_GAP_REACTION = 0.5    # s the ego drives on before it brakes
WALKER_GAP_LATERAL = 10.0    # m: a crossing farther from the ego's heading line is on another road


def ego_could_stop_for(ego, start: np.ndarray) -> bool:
    """Whether ``ego`` (a highway-env vehicle) could stop before a walker starting at ``start``
    (highway-env frame) at ``WALKER_GAP_DECEL`` after ``WALKER_GAP_REACTION``; true for a crossing
    behind the ego's front, off its heading line, or far enough ahead (a stopped ego's crossing)."""
    heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    offset = np.asarray(start, dtype=float) - ego.position
    ahead = float(offset @ heading) - ego.LENGTH / 2
    lateral = abs(float(offset[0] * heading[1] - offset[1] * heading[0]))
    if ahead <= 0.0 or lateral > WALKER_GAP_LATERAL:
        return True
    return ahead > ego.speed * WALKER_GAP_REACTION + ego.speed ** 2 / (2 * WALKER_GAP_DECEL)


def place_stopped_car(env, distance: float) -> None:
    """A stopped car ``distance`` metres ahead in the ego's lane (a test scenario)."""
    from highway_env.vehicle.kinematics import Vehicle

    lane = env.road.network.get_lane(env.vehicle.lane_index)
    s, _ = lane.local_coordinates(env.vehicle.position)
    car = Vehicle(env.road, lane.position(s + distance, 0.0), lane.heading_at(s + distance), 0.0)
    env.road.vehicles = [v for v in env.road.vehicles if v is env.vehicle
                         or np.linalg.norm(v.position - car.position) > 15.0] + [car]


LANE_JOIN = 1.0       # m between a lane's end and the start of a lane it continues into
LANE_AREA_SLACK = 0.05   # m: the sampled lane outlines of a chain are joined without slivers


def lane_areas(network, static) -> list:
    """Each lane of ``network`` with the lanes it continues into and comes from (a start within
    ``LANE_JOIN`` of an end), as one shapely area, world frame; the junction areas of ``static``
    each on their own. The ego keeps its lane while one of them holds its footprint (nuPlan's
    "in common or connected route objects"). ``static.surfaces`` lists the lanes' outlines in
    ``network.lanes_list()`` order, then the junction areas."""
    lanes = network.lanes_dict()   # in lanes_list() order
    indices = list(lanes)
    outlines = {index: shapely.Polygon(static.surfaces[k]) for k, index in enumerate(indices)}
    ends = {index: lane.position(lane.length, 0.0) for index, lane in lanes.items()}
    starts = {index: lane.position(0.0, 0.0) for index, lane in lanes.items()}
    areas = []
    for index in indices:
        chain = [outlines[index]] + [outlines[other] for other in indices if other != index and (
            np.linalg.norm(starts[other] - ends[index]) < LANE_JOIN
            or np.linalg.norm(starts[index] - ends[other]) < LANE_JOIN)]
        areas.append(shapely.union_all(chain).buffer(LANE_AREA_SLACK))
    areas += [shapely.Polygon(surface) for surface in static.surfaces[len(indices):]]
    for area in areas:
        shapely.prepare(area)
    return areas


def ego_route(env) -> np.ndarray:
    """The ego's lane followed through its successors, world frame (y up)."""
    network, lane_index = env.road.network, env.vehicle.lane_index
    points, length = [], 0.0
    while lane_index is not None and length < ROUTE_LENGTH:
        lane = network.get_lane(lane_index)
        s = np.arange(0.0, lane.length, 1.0)
        points += [lane.position(v, 0.0) for v in s]
        length += lane.length
        try:
            successor = network.next_lane(lane_index, position=lane.position(lane.length, 0.0))
        except (KeyError, IndexError, ValueError):
            break
        if successor is None or successor == lane_index or successor[0] == lane_index[0] == successor[1]:
            break
        lane_index = successor
        if len(points) > ROUTE_LENGTH * 2:
            break
    route = np.array(points)
    return np.stack([route[:, 0], -route[:, 1]], axis=1)


def idm_reference_progress(scenario: str, config: ClosedLoopConfig, seed: int, route: np.ndarray) -> float:
    """Metres along the route that an IDM ego makes in the same scenario and time.

    The drive takes as long as an episode's simulation, and it is the same whichever map the ego
    is given: ``vmnbench run`` drives each seed under every map setting. So each process makes
    it once per scene, keyed by everything in ``config`` but the map under test."""
    world = {name: value for name, value in dataclasses.asdict(config).items() if name not in MAP_UNDER_TEST}
    key = repr((scenario, seed, sorted(world.items()), hashlib.sha256(np.ascontiguousarray(route)).hexdigest()))
    if key not in _REFERENCE_PROGRESS:
        _REFERENCE_PROGRESS[key] = _drive_idm_reference(scenario, config, seed, route)
    return _REFERENCE_PROGRESS[key]


def _drive_idm_reference(scenario: str, config: ClosedLoopConfig, seed: int, route: np.ndarray) -> float:
    from highway_env.vehicle.behavior import IDMVehicle

    highway, scene = make_highway(scenario, config, seed)
    env = highway.unwrapped
    road = env.road
    ego = IDMVehicle(road, env.vehicle.position, env.vehicle.heading, env.vehicle.speed)
    ego.target_speed = scene.speed_limit
    road.vehicles[road.vehicles.index(env.vehicle)] = ego
    line = shapely.LineString(route)
    start = line.project(shapely.Point(ego.position[0], -ego.position[1]))
    dt = 1.0 / config.hz
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(int(round(config.duration_s * config.hz))):
            road.act()
            road.step(dt)
    end = line.project(shapely.Point(ego.position[0], -ego.position[1]))
    env.close()
    return max(end - start, 1.0)
