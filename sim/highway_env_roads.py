"""The highway-env roads the traffic runs on (``sim.traffic``, ``sim.closedloop.scenes``).

They override highway-env internals (``Road.step``, ``Road.neighbour_vehicles``,
``RegulatedRoad.enforce_road_rules``), so the package pins highway-env's tested minor version:
``FastRoad`` prefilters the collision loop by distance, ``ConnectedRoad`` finds a vehicle's
neighbours across the joins of lane segments and lets no vehicle drive backwards, and
``NearRegulatedRoad`` applies the priority rules at junctions only between nearby vehicles.
"""
from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.controller import ControlledVehicle


class FastRoad(Road):
    """highway-env's Road with the all-pairs collision loop prefiltered by distance in numpy.

    ``_is_colliding`` itself first rejects pairs farther apart than their half
    diagonals plus the distance travelled in a step, so the outcome is unchanged.
    """

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        everyone = self.vehicles + self.objects
        if len(everyone) < 2:
            return
        positions = np.array([v.position for v in everyone])
        reach = np.array([v.diagonal / 2 + abs(v.speed) * dt for v in everyone])
        distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
        close = distance <= reach[:, None] + reach[None, :]
        count = len(self.vehicles)
        for i, j in zip(*np.nonzero(np.triu(close, 1))):
            if i < count:  # vehicle-vehicle and vehicle-object pairs, as in Road.step
                self.vehicles[i].handle_collisions(everyone[j], dt)


class ConnectedRoad(FastRoad):
    """FastRoad whose neighbour search (``neighbour_vehicles``: IDM's leader, MOBIL's new leader
    and follower) also covers the lane segments that a lane continues and that continue it, so
    a vehicle near a segment's end or start sees the one just across the join. highway-env's own
    option (``neighbour_vehicles_connected_lanes``) matches those segments by lane index, taking
    the leftmost lane where the index is missing: on a generated road a dropped lane's vehicles
    then follow cars in the leftmost lane, and an on-ramp's vehicles are taken to be behind every
    lane past it. Here a segment is connected where its start meets the lane's end (or its end
    the lane's start) within ``JOIN`` metres, as highway-env's lanes join end to end."""

    JOIN = 0.5

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._connected: dict = {}

    def step(self, dt: float) -> None:
        """As FastRoad's, and no vehicle drives backwards: IDM brakes behind a walker or a stopped
        car harder than a stop needs, and highway-env lets a speed fall to ``Vehicle.MIN_SPEED``
        (-40 m/s). A car stopped for walkers reversed at 2.4 m/s and swung into the ego's lane
        (fresh seeds 6400000 + 500, episode 6400135)."""
        super().step(dt)
        for vehicle in self.vehicles:
            vehicle.speed = max(vehicle.speed, 0.0)

    def connected_lanes(self, lane_index) -> list:
        """``(lane, offset)``: the lane itself (offset 0), the segments continuing it (offset: its
        length) and those it continues (offset: minus theirs), in its longitudinal coordinate."""
        if lane_index not in self._connected:
            lane = self.network.get_lane(lane_index)
            start, end = lane.position(0.0, 0.0), lane.position(lane.length, 0.0)
            found = [(lane, 0.0)]
            for lanes in self.network.graph.get(lane_index[1], {}).values():
                found += [(other, lane.length) for other in lanes
                          if np.linalg.norm(other.position(0.0, 0.0) - end) < self.JOIN]
            for targets in self.network.graph.values():
                found += [(other, -other.length) for other in targets.get(lane_index[0], [])
                          if np.linalg.norm(other.position(other.length, 0.0) - start) < self.JOIN]
            self._connected[lane_index] = found
        return self._connected[lane_index]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """The vehicles (or road objects) just ahead of and just behind ``vehicle`` on ``lane_index``
        (default: its own lane) and the segments connected to it; as ``Road.neighbour_vehicles``."""
        from highway_env.vehicle.objects import Landmark

        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lanes = self.connected_lanes(lane_index)
        s = lanes[0][0].local_coordinates(vehicle.position)[0]
        s_front = s_rear = v_front = v_rear = None
        for other in self.vehicles + self.objects:
            if other is vehicle or isinstance(other, Landmark):
                continue
            for lane, offset in lanes:
                s_other, lateral = lane.local_coordinates(other.position)
                if not lane.on_lane(other.position, s_other, lateral, margin=1):
                    continue
                s_other += offset
                if s <= s_other and (s_front is None or s_other <= s_front):
                    s_front, v_front = s_other, other
                if s_other < s and (s_rear is None or s_other > s_rear):
                    s_rear, v_rear = s_other, other
                break
        return v_front, v_rear


class NearRegulatedRoad(RegulatedRoad, FastRoad):
    """highway-env's priority rules at junctions, checking only pairs closer than ``CONFLICT_RADIUS``."""

    CONFLICT_RADIUS = 30.0

    def enforce_road_rules(self) -> None:
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        if len(self.vehicles) < 2:
            return
        positions = np.array([v.position for v in self.vehicles])
        close = np.linalg.norm(positions[:, None] - positions[None], axis=2) < self.CONFLICT_RADIUS
        for i, j in zip(*np.nonzero(np.triu(close, 1))):
            a, b = self.vehicles[i], self.vehicles[j]
            try:
                conflict = self.is_conflict_possible(a, b)
            except IndexError:  # highway-env cannot extrapolate a route onto a road with fewer lanes
                conflict = False
            if conflict:
                yielding = self.respect_priorities(a, b)
                if isinstance(yielding, ControlledVehicle):
                    yielding.target_speed = 0
                    yielding.is_yielding = True
                    yielding.yield_timer = 0
