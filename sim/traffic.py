"""Traffic: highway-env IDM/MOBIL vehicles plus pedestrians at crossings, recorded at 10 Hz.

The recording vehicle (track ``ego``) is one more IDM/MOBIL vehicle with a route,
so it drives with the traffic; it is not collidable, so no scene ends in an ego
crash (others still see it and brake for it). Vehicles are cars, vans and trucks of varied
sizes; pedestrians walk across the crossings and are highway-env road objects
while they are on the road, so IDM vehicles brake for them. Only the
neighbourhood of the ego is simulated (``ACTIVE_RADIUS``): farther vehicles
leave the scene, and entry lanes feed new ones.

Track validity: a step is valid while the agent exists and has not crashed.
A crashed agent is removed at its crash: ``valid`` is False from the crash on,
and ``Recording.crashed`` flags the track (forecasting excludes such samples).
All positions are converted to the world frame (y up) as they are recorded.

The highway-env roads it runs on (faster collision checks and junction rules) are in
``sim.highway_env_roads``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import RoadObject

from sim.highway_env_roads import FastRoad, NearRegulatedRoad
from sim.roads import RoadScene
from sim.static_map import StaticMap

#: agent type -> (length range, width range, height) in metres
SIZES = {"car": ((4.0, 4.9), (1.7, 1.95), 1.5), "van": ((5.0, 6.2), (1.9, 2.1), 2.2),
         "truck": ((7.5, 12.0), (2.4, 2.55), 3.4), "pedestrian": ((0.45, 0.6), (0.45, 0.6), 1.75),
         "ego": ((4.6, 4.6), (1.9, 1.9), 1.6)}
HEIGHTS = {kind: size[2] for kind, size in SIZES.items()}
ACTIVE_RADIUS = 90.0      # metres from the ego inside which traffic is simulated (LiDAR range 70 m)
LOOKUP_MARGIN = 8.0       # metres around a lane's box where vehicles may still belong to it
POPULATE_RADIUS = 700.0   # initial traffic is placed this far around the ego's start
SPAWN_HEADWAY = (1.5, 5.0)  # seconds between vehicles entering at an entry lane


@dataclass
class Recording:
    """Agent states at ``timestamps`` (10 Hz), world frame; arrays are [A, T]."""

    timestamps: np.ndarray
    track_ids: list[str]
    agent_types: list[str]
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    length: np.ndarray   # [A]
    width: np.ndarray
    height: np.ndarray
    crashed: np.ndarray  # [A] bool


class Pedestrian(RoadObject):
    """A walker crossing from ``start`` to ``end`` (highway-env coordinates)."""

    def __init__(self, road, start, end, speed):
        direction = np.asarray(end) - np.asarray(start)
        super().__init__(road, np.asarray(start, dtype=float), float(np.arctan2(direction[1], direction[0])), speed)
        self.end = np.asarray(end, dtype=float)
        self.solid = True

    def walk(self, dt: float) -> bool:
        """Advance; False once it has arrived."""
        remaining = self.end - self.position
        distance = np.linalg.norm(remaining)
        if distance <= self.speed * dt:
            return False
        self.position = self.position + remaining / distance * self.speed * dt
        return True


def simulate(scene: RoadScene, static: StaticMap, rng: np.random.Generator, *, warmup_s: float,
             duration_s: float, hz: float, substeps: int, spacing: tuple[float, float],
             truck_fraction: float, van_fraction: float, pedestrian_rate: float, fast: bool = True) -> Recording:
    """Record the scene's traffic. ``fast=False`` runs stock highway-env roads (the speed baseline)."""
    network = scene.network
    if fast:
        _speed_up_lane_lookup(network)
        road_class = NearRegulatedRoad if scene.regulated else FastRoad
    else:
        road_class = RegulatedRoad if scene.regulated else Road
    road = road_class(network=network, np_random=np.random.RandomState(int(rng.integers(2**31 - 1))))
    sizes: dict[str, tuple] = {}   # track id -> (track id, type, length, width)
    counter = {"veh": 0, "ped": 0}
    ego = _place_ego(scene, road, rng)
    ego.track = ("ego", "ego", ego.LENGTH, ego.WIDTH)
    sizes["ego"] = ego.track

    def new_vehicle(lane_index, s, speed):
        kind = "truck" if rng.random() < truck_fraction else "van" if rng.random() < van_fraction else "car"
        (l0, l1), (w0, w1), _ = SIZES[kind]
        lane = network.get_lane(lane_index)
        vehicle = IDMVehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed,
                             target_speed=float(speed * rng.uniform(0.9, 1.1)))
        vehicle.LENGTH, vehicle.WIDTH = float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1))
        vehicle.diagonal = float(np.hypot(vehicle.LENGTH, vehicle.WIDTH))
        vehicle.randomize_behavior()
        if scene.destinations:
            vehicle.plan_route_to(scene.destinations[int(rng.integers(len(scene.destinations)))])
        counter["veh"] += 1
        vehicle.track = (f"veh-{counter['veh']:04d}", kind, vehicle.LENGTH, vehicle.WIDTH)
        sizes[vehicle.track[0]] = vehicle.track
        dormant.append(vehicle)

    # Initial traffic on every painted lane (connectors inside junctions stay empty), random gaps.
    # Vehicles far from the ego wait, frozen, until it comes within ACTIVE_RADIUS.
    dormant: list[IDMVehicle] = []
    for lane_index in _lane_indices(network):
        lane = network.get_lane(lane_index)
        if not lane.line_types or all(t == 0 for t in lane.line_types):
            continue
        s = float(rng.uniform(0, spacing[1]))
        while s < lane.length - 5:
            p = lane.position(s, 0.0)
            if 10.0 < np.linalg.norm(p - ego.position) < POPULATE_RADIUS:
                new_vehicle(lane_index, s, lane.speed_limit * float(rng.uniform(0.6, 0.95)))
            s += float(rng.uniform(*spacing))

    entries = _entry_lanes(network)
    next_spawn = {index: float(rng.uniform(*SPAWN_HEADWAY)) for index in entries}
    crossings = [crossing_axis(ring) for ring in static.crossings]
    pedestrians: list[Pedestrian] = []
    dt = 1.0 / (hz * substeps)
    steps_warm, steps_rec = int(round(warmup_s * hz)), int(round(duration_s * hz))
    rows: dict[str, dict[int, tuple]] = {}
    crashed: set[str] = set()
    for step in range(steps_warm + steps_rec):
        time = step / hz
        for _ in range(substeps):
            road.act()
            road.step(dt)
            pedestrians = walk(road, pedestrians, dt)
        _spawn(entries, next_spawn, time, network, road, ego, rng, new_vehicle)
        if dormant:
            near = np.linalg.norm(np.array([v.position for v in dormant]) - ego.position, axis=1) < ACTIVE_RADIUS
            active = np.array([v.position for v in road.vehicles])
            for v in (v for v, n in zip(dormant, near) if n):
                if np.min(np.linalg.norm(active - v.position, axis=1)) > 15.0:  # else traffic took its place
                    road.vehicles.append(v)
            dormant = [v for v, n in zip(dormant, near) if not n]
        for ped in new_pedestrians(road, crossings, ego, rng, pedestrian_rate / 60.0 / hz, counter):
            sizes[ped.track[0]] = ped.track
            pedestrians.append(ped)
            road.objects.append(ped)
        # Remove crashed, finished and far-away vehicles (the ego stays).
        keep = []
        for v in road.vehicles:
            track = v.track[0]
            if v.crashed and track != "ego":
                crashed.add(track)
                continue
            if v is not ego and (np.linalg.norm(v.position - ego.position) > ACTIVE_RADIUS * 1.2
                                 or _past_dead_end(network, v)):
                continue
            keep.append(v)
        road.vehicles = keep
        for p in pedestrians:
            if getattr(p, "hit", False):
                crashed.add(p.track[0])
        for p in [p for p in pedestrians if p.track[0] in crashed]:
            pedestrians.remove(p)
            road.objects.remove(p)
        if ego.crashed:
            crashed.add("ego")
        if step < steps_warm:
            continue
        k = step - steps_warm
        for agent in list(road.vehicles) + pedestrians:
            track, kind, length, width = agent.track
            if track in crashed:
                continue
            heading = -float(agent.heading)
            rows.setdefault(track, {})[k] = (float(agent.position[0]), -float(agent.position[1]),
                                             float(np.arctan2(np.sin(heading), np.cos(heading))), float(agent.speed))
    return _to_recording(rows, sizes, crashed, steps_rec, hz)


def _speed_up_lane_lookup(network) -> None:
    """Make ``network.get_closest_lane_index`` test only lanes whose box is near the position.

    highway-env scans every lane for every vehicle at every step; the answer is
    the same when the scan is restricted to lanes within LOOKUP_MARGIN of the
    position (it falls back to the full scan when none is).
    """
    indices = _lane_indices(network)
    boxes = []
    for index in indices:
        lane = network.get_lane(index)
        points = np.array([lane.position(s, 0.0) for s in np.linspace(0, lane.length, 12)])
        boxes.append(np.concatenate([points.min(axis=0), points.max(axis=0)]))
    boxes = np.array(boxes)
    lanes = [network.get_lane(index) for index in indices]
    full_search = network.get_closest_lane_index

    def closest(position, heading=None):
        near = np.flatnonzero(np.all(position >= boxes[:, :2] - LOOKUP_MARGIN, axis=1)
                              & np.all(position <= boxes[:, 2:] + LOOKUP_MARGIN, axis=1))
        if len(near) == 0:
            return full_search(position, heading)
        distances = [lanes[k].distance_with_heading(position, heading) for k in near]
        return indices[near[int(np.argmin(distances))]]

    network.get_closest_lane_index = closest


def walk(road, pedestrians: list, dt: float) -> list:
    """Move the walkers; those that arrived leave the road."""
    walking = []
    for pedestrian in pedestrians:
        if pedestrian.walk(dt):
            walking.append(pedestrian)
        else:
            road.objects.remove(pedestrian)
    return walking


def new_pedestrians(road, crossings, ego, rng, probability: float, counter: dict) -> list:
    """Walkers that step onto the crossings near the ego this step (one draw per crossing)."""
    out = []
    ego_world = _to_hw(ego.position)  # the same mirror maps world -> highway-env and back
    for axis in crossings:
        if rng.random() >= probability or np.linalg.norm(axis[0] - ego_world) >= ACTIVE_RADIUS:
            continue
        start, end = (axis[0], axis[1]) if rng.random() < 0.5 else (axis[1], axis[0])
        offset = axis[2] * float(rng.uniform(-0.35, 0.35))
        ped = Pedestrian(road, _to_hw(start + offset), _to_hw(end + offset), float(rng.uniform(1.0, 1.6)))
        (l0, l1), (w0, w1), _ = SIZES["pedestrian"]
        ped.LENGTH, ped.WIDTH = float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1))
        ped.diagonal = float(np.hypot(ped.LENGTH, ped.WIDTH))
        counter["ped"] += 1
        ped.track = (f"ped-{counter['ped']:04d}", "pedestrian", ped.LENGTH, ped.WIDTH)
        out.append(ped)
    return out


def _to_hw(point) -> np.ndarray:
    return np.array([point[0], -point[1]], dtype=float)


def crossing_axis(ring: np.ndarray):
    """World points 1.5 m beyond both ends of a crossing, and its half extent along the road."""
    a, b, c, d = ring[:4]
    start, end = (a + d) / 2, (b + c) / 2
    unit = (end - start) / np.linalg.norm(end - start)
    return start - 1.5 * unit, end + 1.5 * unit, (c - b) / 2


def _lane_indices(network) -> list[tuple]:
    return [(a, b, i) for a, targets in network.graph.items() for b, lanes in targets.items()
            for i in range(len(lanes))]


def _entry_lanes(network) -> list[tuple]:
    targets = {b for ts in network.graph.values() for b in ts}
    return [index for index in _lane_indices(network) if index[0] not in targets]


def _past_dead_end(network, vehicle) -> bool:
    _, to, _ = vehicle.lane_index
    if network.graph.get(to):
        return False
    s, _ = vehicle.lane.local_coordinates(vehicle.position)
    return s > vehicle.lane.length + 2.0


def _place_ego(scene: RoadScene, road: Road, rng: np.random.Generator) -> IDMVehicle:
    """The ego starts on an entry lane (or any lane on closed tracks), routed to a destination."""
    network = road.network
    candidates = _entry_lanes(network) or _lane_indices(network)
    if scene.approach_lanes:  # start where the route leads through the junction during recording
        candidates = [c for c in scene.approach_lanes if c in _lane_indices(network)] or candidates
    lane_index = candidates[int(rng.integers(len(candidates)))]
    lane = network.get_lane(lane_index)
    speed = scene.speed_limit * 0.8
    lead = 8.0 * speed if scene.approach_lanes else 0.0  # reach the junction a few seconds into the recording
    s = float(np.clip(lane.length - lead, 5.0, max(lane.length - 5.0, 5.0)))
    if not scene.approach_lanes:
        s = float(rng.uniform(5.0, min(300.0, max(lane.length - 5.0, 6.0))))  # traffic behind it too
    ego = IDMVehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed, target_speed=scene.speed_limit * 0.9)
    ego.LENGTH, ego.WIDTH = SIZES["ego"][0][0], SIZES["ego"][1][0]
    ego.diagonal = float(np.hypot(ego.LENGTH, ego.WIDTH))
    # A recording car that crashes ends its scene's keyframes; real logs have no such scenes, so
    # the ego is not collidable (other vehicles still see it and brake for it).
    ego.collidable = False
    if scene.destinations:
        ego.plan_route_to(scene.destinations[int(rng.integers(len(scene.destinations)))])
    road.vehicles.append(ego)
    return ego


def _spawn(entries, next_spawn, time, network, road, ego, rng, new_vehicle) -> None:
    """Feed traffic in along the entry lanes, where they enter the simulated bubble around the ego.

    An entry lane's vehicles appear at its most upstream point within
    ``ACTIVE_RADIUS - 5`` m of the ego (beyond LiDAR range), as if they had
    driven there from the lane's start.
    """
    for index in entries:
        if time < next_spawn[index]:
            continue
        next_spawn[index] = time + float(rng.uniform(*SPAWN_HEADWAY))
        lane = network.get_lane(index)
        stations = np.arange(2.0, max(lane.length - 5.0, 2.0) + 1e-9, 5.0)
        points = np.array([lane.position(station, 0.0) for station in stations])
        inside = np.flatnonzero(np.linalg.norm(points - ego.position, axis=1) < ACTIVE_RADIUS - 5.0)
        if len(inside) == 0:
            continue
        start = points[inside[0]]
        if all(np.linalg.norm(v.position - start) > 12.0 for v in road.vehicles):
            new_vehicle(index, float(stations[inside[0]]), lane.speed_limit * float(rng.uniform(0.6, 0.95)))


def _to_recording(rows, sizes, crashed, steps, hz) -> Recording:
    by_track = {info[0]: info for info in sizes.values()}
    ids = sorted(rows, key=lambda t: (t != "ego", t))
    a = len(ids)
    arrays = {name: np.zeros((a, steps)) for name in ("x", "y", "heading", "speed")}
    valid = np.zeros((a, steps), dtype=bool)
    for i, track in enumerate(ids):
        for k, (x, y, h, v) in rows[track].items():
            arrays["x"][i, k], arrays["y"][i, k], arrays["heading"][i, k], arrays["speed"][i, k] = x, y, h, v
            valid[i, k] = True
    types = [by_track[t][1] for t in ids]
    return Recording(np.arange(steps) / hz, ids, types, arrays["x"], arrays["y"], arrays["heading"], arrays["speed"],
                     valid, np.array([by_track[t][2] for t in ids]), np.array([by_track[t][3] for t in ids]),
                     np.array([HEIGHTS[k] for k in types]), np.array([t in crashed for t in ids]))
