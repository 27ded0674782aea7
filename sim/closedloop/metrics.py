"""Closed-loop metrics after nuPlan's closed-loop score (CLS), on recorded traces.

score = (product of multipliers) x (weighted mean of the other terms), where
- multipliers: no at-fault collision (0 with a vehicle or pedestrian, 0.5 with a
  static object), drivable-area compliance (0 if any footprint corner is more
  than 0.3 m outside the drivable area), driving-direction compliance (1, 0.5 or 0
  for up to 2 m, up to 6 m, or more of progress against the route within 1 s),
  making progress (0 when the progress ratio is below 0.2);
- weighted terms: time-to-collision within bound (5), progress ratio (5),
  speed-limit compliance (4), comfort (2).

At fault is nuPlan's rule (``collisions``): a collision with a stopped road user, one across
the ego's front edge, or one with its side while no lane holds the ego's footprint.

Thresholds are nuPlan's defaults, collected in ``ScoreConfig``. Everything is in
the world frame, metres and seconds; traces are sampled at a fixed step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import shapely
from scipy.ndimage import convolve1d
from scipy.signal import savgol_coeffs

from sim.closedloop.trace import Trace, Traces, box_corners, boxes_overlap, overlaps_each


@dataclass
class ScoreConfig:
    drivable_tolerance: float = 0.3            # m outside the drivable area still compliant
    direction_window: float = 1.0              # s over which backward progress is summed
    direction_minor: float = 2.0               # m backward: score 0.5
    direction_major: float = 6.0               # m backward: score 0
    min_progress_ratio: float = 0.2
    ttc_threshold: float = 0.95                # s
    ttc_horizon: float = 1.0                   # s of constant-velocity projection
    ttc_step: float = 0.1                      # s
    stopped_speed: float = 0.05                # m/s: a stopped ego is never at fault, nor in TTC
    max_overspeed: float = 2.23                # m/s of mean overspeed that scores 0
    max_lon_accel: float = 2.40                # m/s^2
    min_lon_accel: float = -4.05
    max_abs_lat_accel: float = 4.89
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95             # rad/s
    max_abs_yaw_accel: float = 1.93            # rad/s^2
    weights: dict = field(default_factory=lambda: {"ttc": 5.0, "progress": 5.0, "speed_limit": 4.0,
                                                   "comfort": 2.0})


def at_fault_collisions(ego: Trace, agents: list[Trace], cfg: ScoreConfig | None = None,
                        crashed: bool = False, lane_areas: list | None = None) -> list[dict]:
    """The collisions of ``collisions`` where the ego is at fault."""
    return [event for event in collisions(ego, agents, cfg, crashed, lane_areas) if event["at_fault"]]


def collisions(ego: Trace, agents: list[Trace], cfg: ScoreConfig | None = None,
               crashed: bool = False, lane_areas: list | None = None) -> list[dict]:
    """The first contact with each agent, and whether the ego is at fault, nuPlan's rule: each contact
    gets a type (``collision_type``), and the ego is at fault for a collision with a stopped
    road user, for one with its front edge, and for one with its side when it is not within
    one lane then (changing lanes, or off the lanes). A road user running into the ego from
    behind, or into its side while it keeps its lane, is at fault itself.

    ``lane_areas``: shapely areas, each a lane with the lanes it continues into
    (``sim.closedloop.scenes.lane_areas``); the ego keeps its lane when one of them holds its
    whole footprint. None: lanes unknown, every side collision counts (the planner's
    cautious reading of its proposals).
    ``crashed``: the simulator ended the trace on a collision of the ego (``foreseen_contacts``),
    which the recorded boxes need not show.
    Each event: ``{"step", "time", "kind"}`` (the other party's kind), ``"type"`` and ``"at_fault"``.
    """
    cfg = ScoreConfig() if cfg is None else cfg
    last = len(ego.timestamps) - 1
    ego_corners = ego.corners()
    events, touching_at_end = [], False
    for agent, touching, t, contact in first_contacts(ego, agents):
        touching_at_end |= bool(touching[last])
        kind = collision_type(contact, (ego.x[t], ego.y[t]), ego_corners[t], ego.speed[t], ego.heading[t],
                              ego.length, agent.corners()[t], agent.speed[t], cfg)
        events.append({"step": t, "time": float(ego.timestamps[t]), "kind": agent.kind, "type": kind,
                       "at_fault": _at_fault(kind, ego_corners[t], lane_areas)})
    if crashed and not touching_at_end:
        t = last - 1
        dt = float(ego.timestamps[last] - ego.timestamps[t])
        ego_box = _moved_box(ego, t, dt)[0]   # where foreseen_contacts tests the ego's box
        for agent, contact, centre in foreseen_contacts(ego, agents):
            agent_box = _moved_box(agent, t, dt)[0]
            kind = collision_type(contact, centre, ego_box, ego.speed[t], ego.heading[t], ego.length, agent_box,
                                  agent.speed[t], cfg)
            events.append({"step": last, "time": float(ego.timestamps[last]), "kind": agent.kind, "type": kind,
                           "at_fault": _at_fault(kind, ego_box, lane_areas)})
    return events


def collision_type(contact: shapely.Point, centre, ego_box: np.ndarray, ego_speed: float, heading: float,
                   length: float, other_box: np.ndarray, other_speed: float, cfg: ScoreConfig) -> str:
    """nuPlan's type of a collision (its ``CollisionType``), the first that applies: the ego
    stopped; the other party stopped; the contact behind the ego's rear axle region (the other
    ran into it); the other's box across the ego's front edge (``ego_box`` [4, 2] corners in
    ``box_corners`` order, front-left and front-right first); else a side collision."""
    if ego_speed <= cfg.stopped_speed:
        return "stopped_ego"
    if other_speed <= cfg.stopped_speed:
        return "stopped_track"
    if hit_from_behind(contact, centre, heading, length):
        return "active_rear"
    if shapely.intersects(shapely.LineString(ego_box[:2]), shapely.Polygon(other_box)):
        return "active_front"
    return "active_lateral"


def _at_fault(kind: str, ego_box: np.ndarray, lane_areas: list | None) -> bool:
    if kind in ("stopped_track", "active_front"):
        return True
    if kind != "active_lateral":
        return False
    if lane_areas is None:
        return True
    footprint = shapely.Polygon(ego_box)
    return not any(shapely.contains(area, footprint) for area in lane_areas)


def first_contacts(ego: Trace, agents: list[Trace]):
    """For each agent whose box touches the ego's: ``(agent, touching [T], first step, contact
    point)``, the contact point being the centroid of the two boxes' overlap at that step."""
    ego_corners = ego.corners()
    for agent, overlaps in zip(agents, overlaps_each(ego_corners, [agent.corners() for agent in agents])):
        touching = overlaps & agent.valid & ego.valid
        if touching.any():
            t = int(np.argmax(touching))
            corners = agent.corners()
            overlap = shapely.intersection(shapely.Polygon(ego_corners[t]), shapely.Polygon(corners[t]))
            yield agent, touching, t, shapely.centroid(overlap)


def foreseen_contacts(ego: Trace, agents: list[Trace]) -> list[tuple[Trace, shapely.Point, tuple[float, float]]]:
    """The collision highway-env ended an episode on, where the recorded boxes do not touch:
    ``(agent, contact point, the ego's centre then)`` for each agent it was with.

    highway-env foresees a collision: where two boxes moving on at constant velocity would
    overlap within the next step (its swept separating-axis test, ``are_polygons_intersecting``),
    it pushes the two apart and marks both crashed, so the episode ends with boxes that never
    touched. Its test is repeated on the boxes of the step before the last; the contact is taken
    on the boxes moved one step on (their overlap's centroid, or the point midway between them).
    Where the test finds no one (a walker moves after the simulator's check), the agent nearest
    to the ego is taken."""
    from highway_env.utils import are_polygons_intersecting

    last = len(ego.timestamps) - 1
    if last < 1:
        return []
    t, dt = last - 1, float(ego.timestamps[last] - ego.timestamps[last - 1])
    ego_box, centre = _moved_box(ego, t, dt)
    ego_now = np.vstack([ego.corners()[t], ego.corners()[t][:1]])
    ego_step = ego.speed[t] * dt * np.array([np.cos(ego.heading[t]), np.sin(ego.heading[t])])
    found, nearest = [], (np.inf, None)
    for agent in agents:
        if not agent.valid[t]:
            continue
        box, _ = _moved_box(agent, t, dt)
        moved = shapely.Polygon(ego_box), shapely.Polygon(box)
        gap = float(shapely.distance(*moved))
        agent_now = np.vstack([agent.corners()[t], agent.corners()[t][:1]])
        agent_step = agent.speed[t] * dt * np.array([np.cos(agent.heading[t]), np.sin(agent.heading[t])])
        _, will_intersect, _ = are_polygons_intersecting(ego_now, agent_now, ego_step, agent_step)
        contact = shapely.centroid(shapely.intersection(*moved)) if gap == 0.0 else \
            shapely.centroid(shapely.shortest_line(*moved))
        if will_intersect:
            found.append((agent, contact, centre))
        elif gap < nearest[0]:
            nearest = gap, (agent, contact, centre)
    return found or ([nearest[1]] if nearest[1] is not None else [])


def hit_from_behind(contact: shapely.Point, centre, heading: float, length: float) -> bool:
    """Whether a contact at ``contact`` lies behind the rear axle region of a vehicle of ``length``
    centred at ``centre`` with ``heading``: the other party ran into it."""
    dx, dy = shapely.get_x(contact) - centre[0], shapely.get_y(contact) - centre[1]
    return bool(np.cos(heading) * dx + np.sin(heading) * dy < -length / 4)


def _moved_box(trace: Trace, t: int, dt: float) -> tuple[np.ndarray, tuple[float, float]]:
    """The corners [4, 2] and the centre of ``trace``'s box at step ``t`` moved ``dt`` seconds at
    constant velocity."""
    reach = trace.speed[t] * dt
    x, y = trace.x[t] + np.cos(trace.heading[t]) * reach, trace.y[t] + np.sin(trace.heading[t]) * reach
    return box_corners(np.asarray(x), np.asarray(y), np.asarray(trace.heading[t]), trace.length, trace.width), (x, y)


def drivable_area_violation(ego: Trace, drivable_area) -> np.ndarray:
    """[T] largest distance (m) of a footprint corner outside the drivable area."""
    corners = ego.corners().reshape(-1, 2)
    distance = shapely.distance(shapely.points(corners), drivable_area)
    return distance.reshape(-1, 4).max(axis=1)


def route_progress(ego: Trace, route: np.ndarray) -> np.ndarray:
    """[T] arc length along the route polyline of the ego's projection."""
    line = shapely.LineString(route)
    return shapely.line_locate_point(line, shapely.points(np.c_[ego.x, ego.y]))


def driving_direction_score(progress: np.ndarray, timestamps: np.ndarray, cfg: ScoreConfig) -> float:
    step = float(np.median(np.diff(timestamps))) if len(timestamps) > 1 else cfg.direction_window
    window = max(int(round(cfg.direction_window / step)), 1)
    if len(progress) <= window:
        backward = max(0.0, progress[0] - progress[-1])
    else:
        backward = max(0.0, float(np.max(progress[:-window] - progress[window:])))
    if backward > cfg.direction_major:
        return 0.0
    return 0.5 if backward > cfg.direction_minor else 1.0


def min_time_to_collision(ego: Trace, agents: list[Trace], cfg: ScoreConfig | None = None) -> np.ndarray:
    """[T] time (s) until the constant-velocity projections of the ego and some agent overlap
    (inf when none within the horizon, or while the ego is stopped). Agents already in
    contact or behind the ego are left out, as nuPlan does."""
    cfg = ScoreConfig() if cfg is None else cfg
    horizons = np.arange(0.0, cfg.ttc_horizon + 1e-9, cfg.ttc_step)
    ego_boxes = ego.projected(horizons)
    hit = np.zeros((len(horizons), len(ego.timestamps)), dtype=bool)
    for agent in agents:
        hit |= boxes_overlap(ego_boxes, agent.projected(horizons)) & agent.valid & _ahead_of(ego, agent)
    hit &= ego.speed > cfg.stopped_speed
    return np.where(hit.any(axis=0), horizons[np.argmax(hit, axis=0)], np.inf)


def _ahead_of(ego: Trace, agent: Trace) -> np.ndarray:
    dx, dy = agent.x - ego.x, agent.y - ego.y
    return np.cos(ego.heading) * dx + np.sin(ego.heading) * dy > 0


def speed_limit_score(ego: Trace, speed_limit, cfg: ScoreConfig) -> float:
    overspeed = np.maximum(0.0, ego.speed - np.broadcast_to(speed_limit, ego.speed.shape))
    return float(max(0.0, 1.0 - overspeed.mean() / cfg.max_overspeed))


def comfort_terms(ego: Trace | Traces, window_s: float = 1.5) -> dict[str, np.ndarray]:
    """Longitudinal/lateral acceleration, jerk and yaw rates ([T], or [R, T] for ``Traces``), as
    nuPlan computes them: derivatives of a Savitzky-Golay fit (order 2, ``window_s`` long) rather
    than raw finite differences, which at 10 Hz would turn centimetre jitter into jerk violations."""
    t = ego.timestamps
    dt = float(np.median(np.diff(t)))
    window = min(int(round(window_s / dt)) | 1, len(t) if len(t) % 2 else len(t) - 1)
    heading = np.unwrap(ego.heading, axis=-1)
    if window < 5:
        lon_accel, yaw_rate = np.gradient(ego.speed, t, axis=-1), np.gradient(heading, t, axis=-1)
        lon_jerk, yaw_accel = np.gradient(lon_accel, t, axis=-1), np.gradient(yaw_rate, t, axis=-1)
    else:
        def derivative(values, order):
            return convolve1d(values, _savgol_kernel(window, order, dt), axis=-1, mode="mirror")
        lon_accel, lon_jerk = derivative(ego.speed, 1), derivative(ego.speed, 2)
        yaw_rate, yaw_accel = derivative(heading, 1), derivative(heading, 2)
    return {"lon_accel": lon_accel, "lat_accel": ego.speed * yaw_rate, "lon_jerk": lon_jerk,
            "yaw_rate": yaw_rate, "yaw_accel": yaw_accel}


@lru_cache(maxsize=32)
def _savgol_kernel(window: int, derivative: int, delta: float) -> np.ndarray:
    """What ``scipy.signal.savgol_filter(..., polyorder=2, mode="mirror")`` convolves with;
    computed once, not at every one of the planner's thousands of comfort checks."""
    return savgol_coeffs(window, 2, deriv=derivative, delta=delta)


def comfort_within(ego: Trace | Traces, cfg: ScoreConfig) -> np.ndarray:
    """Whether every comfort term stays within its bound: a bool ([], or [R] for ``Traces``)."""
    if len(ego.timestamps) < 3:
        return np.ones(ego.speed.shape[:-1], dtype=bool)
    c = comfort_terms(ego)
    return ((c["lon_accel"].min(axis=-1) >= cfg.min_lon_accel) & (c["lon_accel"].max(axis=-1) <= cfg.max_lon_accel)
            & (np.abs(c["lat_accel"]).max(axis=-1) <= cfg.max_abs_lat_accel)
            & (np.abs(c["lon_jerk"]).max(axis=-1) <= cfg.max_abs_lon_jerk)
            & (np.abs(c["yaw_rate"]).max(axis=-1) <= cfg.max_abs_yaw_rate)
            & (np.abs(c["yaw_accel"]).max(axis=-1) <= cfg.max_abs_yaw_accel))


def comfort_score(ego: Trace, cfg: ScoreConfig) -> float:
    return 1.0 if comfort_within(ego, cfg) else 0.0


def closed_loop_score(ego: Trace, agents: list[Trace], drivable_area, route: np.ndarray,
                      reference_progress: float, speed_limit, cfg: ScoreConfig | None = None,
                      crashed: bool = False, lane_areas: list | None = None) -> dict:
    """All terms of the closed-loop score for one episode, and the score itself.

    Args:
        ego: the ego's trace; agents: everyone else's.
        drivable_area: shapely geometry of the drivable surface.
        route: [N, 2] the ego's route centreline (progress and direction are measured on it).
        reference_progress: metres a reference driver makes along the route in the episode.
        speed_limit: m/s, a scalar or [T].
        crashed: the simulator ended the episode on a collision of the ego (see ``at_fault_collisions``).
        lane_areas: the road's lanes, each with its continuations (see ``at_fault_collisions``).
    """
    cfg = ScoreConfig() if cfg is None else cfg
    if not (np.isfinite(reference_progress) and reference_progress > 0):
        raise ValueError(f"reference_progress: must be a positive distance, got {reference_progress}")
    contacts = collisions(ego, agents, cfg, crashed, lane_areas)
    at_fault = [event for event in contacts if event["at_fault"]]
    collision_multiplier = 1.0
    for event in at_fault:
        collision_multiplier = min(collision_multiplier, 0.5 if event["kind"] == "static" else 0.0)
    outside = drivable_area_violation(ego, drivable_area)
    progress = route_progress(ego, route)
    progress_ratio = float(np.clip((progress[-1] - progress[0]) / reference_progress, 0.0, 1.0))
    ttc = min_time_to_collision(ego, agents, cfg)
    multipliers = {
        "no_at_fault_collisions": collision_multiplier,
        "drivable_area_compliance": float(outside.max() <= cfg.drivable_tolerance),
        "driving_direction_compliance": driving_direction_score(progress, ego.timestamps, cfg),
        "making_progress": float(progress_ratio >= cfg.min_progress_ratio),
    }
    terms = {
        "ttc": float(ttc.min() >= cfg.ttc_threshold),
        "progress": progress_ratio,
        "speed_limit": speed_limit_score(ego, speed_limit, cfg),
        "comfort": comfort_score(ego, cfg),
    }
    weighted = sum(cfg.weights[k] * v for k, v in terms.items()) / sum(cfg.weights.values())
    step = float(np.median(np.diff(ego.timestamps))) if len(ego.timestamps) > 1 else 0.0
    distance_km = float(np.sum(np.hypot(np.diff(ego.x), np.diff(ego.y)))) / 1000.0
    return {
        "score": float(np.prod(list(multipliers.values())) * weighted),
        **multipliers,
        **terms,
        "at_fault_collisions": len(at_fault),
        "other_collisions": len(contacts) - len(at_fault),   # the other party at fault (nuPlan's rule)
        "collisions_per_km": len(at_fault) / distance_km if distance_km > 0 else 0.0,
        "off_road_time": float(np.sum(outside > cfg.drivable_tolerance) * step),
        "min_ttc": float(min(ttc.min(), cfg.ttc_horizon)),  # capped: beyond the projection nothing is known
        "max_outside_drivable": float(outside.max()),
        "progress_m": float(progress[-1] - progress[0]),
    }
