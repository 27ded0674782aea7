"""A PDM-Closed-style planner (Dauner et al. 2023) that sees only the map under test and forecasts.

Every planning step, in the ego frame (x forward, y left):
1. a reference path: the map's lane centre line nearest the ego (``centerline``
   elements when the map has them, else centres of lanes found between
   neighbouring dividers and boundaries); when this step's map shows no lane,
   the lane path of an earlier step (``memory``, moved with the ego), as long as
   the ego is still on it; without either, the path of the vehicle ahead or an
   arc that continues the ego's own recent yaw rate;
2. proposals: the path shifted by each lateral offset, driven by IDM towards
   each fraction of the speed limit, behind the nearest forecast agent in the
   corridor;
3. each proposal is scored against the agents' most likely forecasts with the
   closed-loop terms (at-fault collision and drivable-area multipliers; progress,
   time to collision and comfort) and the best one is kept;
4. pure pursuit turns it into a steering angle, its first IDM step into an
   acceleration.

This module owns the planner's configuration, its inputs and output, and how the steps
compose; the proposals' IDM rollouts are here too. The lanes come from
``sim.closedloop.lane_corridors``, the scores from ``sim.closedloop.scoring``, the steering
from ``sim.closedloop.pure_pursuit``; ``sim.closedloop.paths`` holds the polyline geometry.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import shapely

from sim.closedloop.lane_corridors import drivable_area, ego_lane, lane_corridors
from sim.closedloop.metrics import ScoreConfig
from sim.closedloop.paths import extended, offset_sideways, poses_along, with_tail
from sim.closedloop.pure_pursuit import pure_pursuit_steering
from sim.closedloop.scoring import proposal_scores, time_to_contact
from sim.closedloop.trace import Trace, Traces
from vmn.types import VectorMap

#: m added to the corridor's half-width where agents far from every path are left out of the
#: IDM rollouts: far more than rounding, so that only agents that cannot matter are.
BOUNDS_SLACK = 1e-6


@dataclass
class PlannerConfig:
    horizon: float = 4.0                       # s of each proposal
    step: float = 0.1                          # s
    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    min_lane_width: float = 2.5                # m between two lines that bound one lane
    max_lane_width: float = 6.0                # highway-env racetrack lanes are 5 m wide
    max_lane_distance: float = 3.0             # m: a lane centre further from the ego is not its lane
    # A predicted map ranks its elements by score (down to the map model's own threshold, set for
    # map AP); the planner steers by the confident ones alone. Ground truth scores 1.
    min_element_score: float = 0.3
    successor_gap: float = 1.0                 # m between a lane segment's end and the next one's start
    max_join_turn: float = 0.6                 # rad: lines meeting end to end at a sharper angle stay apart
    memory_tail: float = 10.0                  # m of a remembered lane kept behind the ego (its drivable area)
    station_spacing: float = 2.0               # m between cross-sections when deriving lane centres
    path_length: float = 80.0                  # m of reference path kept ahead
    idm_accel: float = 1.5                     # m/s^2
    idm_comfort_decel: float = 3.0
    idm_time_headway: float = 1.5              # s
    idm_min_gap: float = 2.0                   # m
    idm_delta: float = 4.0
    max_decel: float = 8.0                     # m/s^2 the rollout may brake with: scenes.EGO_ACCELERATION_RANGE
    corridor_margin: float = 0.5               # m beyond the two half-widths for an agent to count as ahead
    # m by which the proposals keep clear of every forecast agent's box: a rollout grazing a car
    # by less is scored as touching it. The rollout follows its path exactly and the ego does
    # not: passing a car stopped across a lane line 0.25 m apart, the ego cut the curve that
    # followed by more and touched it (fresh seed 8600355). 0.3 m changed 5 of 60 other
    # episodes (seeds 6400000-6400059), the mean score by -0.001.
    clearance: float = 0.3
    drivable_half_width: float = 2.0           # m either side of a lane centre that is drivable
    # m a proposal's footprint may leave the planner's drivable area: none, so that the metric's
    # 0.3 m tolerance is left for the controller's tracking error (planning to the tolerance's
    # edge put the ego 0.37 m off the road on a curve).
    drivable_margin: float = 0.0
    # Pure pursuit drives inside a curve of radius R on a circle of radius sqrt(R^2 - L^2):
    # a short lookahead L keeps highway-env's 15-20 m hairpins within the lane.
    lookahead_min: float = 3.0                 # m, pure pursuit
    lookahead_time: float = 0.4                # s, pure pursuit lookahead grows with speed
    # highway-env's vehicles are 5 m x 2 m, and its kinematic bicycle turns at
    # speed * sin(beta) / (length / 2) with beta = atan(tan(steering) / 2).
    ego_length: float = 5.0
    ego_width: float = 2.0
    # PDM-Closed's emergency brake: below this speed, where the chosen proposal runs into someone
    # ahead or beside within emergency_brake_time, the ego brakes at max_decel instead. The IDM
    # rollouts start off from a stop while a walker is still beside the lane and brake only once
    # it is in the corridor, too late at a crossing's edge (fresh seeds 4100000 + 500: episodes
    # 4100243 and 4100427 ran into walkers at 1-2 m/s).
    emergency_brake_speed: float = 5.0         # m/s
    emergency_brake_time: float = 2.0          # s


@dataclass
class AgentForecast:
    """One agent's forecast in the ego frame: its most likely trajectory [T, 2] from now
    (t = 0 first) at the planner's step, and its size."""

    trajectory: np.ndarray
    length: float
    width: float
    kind: str = "vehicle"
    history: np.ndarray | None = None          # [H, 2] observed positions, oldest first


@dataclass
class Plan:
    trajectory: np.ndarray                     # [T, 2] ego frame
    speeds: np.ndarray                         # [T]
    acceleration: float                        # m/s^2 for the next step
    steering: float                            # rad
    score: float
    offset: float
    target_speed: float
    used_map: bool                             # the reference path came from this step's map
    reference: np.ndarray | None = None        # [N, 2] that lane path (ego frame), to remember
    used_memory: bool = False                  # the reference path was an earlier step's lane


def reference_path(centerlines: list[np.ndarray], yaw_rate: float, speed: float,
                   cfg: PlannerConfig) -> tuple[np.ndarray, bool]:
    """The centre line the ego drives on (``lane_corridors.ego_lane``), from the ego on;
    else an arc continuing its yaw rate. Returns ``(path [N, 2], from_map)``."""
    lane = ego_lane(centerlines, cfg)
    if lane is not None:
        return extended(lane, cfg.path_length), True
    curvature = yaw_rate / max(speed, 1.0)
    s = np.linspace(0.0, cfg.path_length, int(cfg.path_length) + 1)
    heading = curvature * s
    arc = np.stack([np.cumsum(np.r_[0, np.diff(s)] * np.cos(heading)),
                    np.cumsum(np.r_[0, np.diff(s)] * np.sin(heading))], axis=1)
    return arc, False


def plan(vector_map: VectorMap | None, agents: list[AgentForecast], speed: float, speed_limit: float,
         yaw_rate: float = 0.0, cfg: PlannerConfig | None = None, memory: np.ndarray | None = None) -> Plan:
    """Choose the best proposal for the next ``cfg.horizon`` seconds.

    ``memory`` [N, 2] is an earlier plan's ``reference`` (a lane path from an earlier map)
    moved into the current ego frame: a predicted map that misses the ego's lane for a few
    steps then costs less than losing the lane (the arc fallback keeps any turn it is in)."""
    cfg = PlannerConfig() if cfg is None else cfg
    corridors = lane_corridors(vector_map, cfg)
    centerlines = [centre for centre, _ in corridors]
    path, from_map = reference_path(centerlines, yaw_rate, speed, cfg)
    from_memory = False
    if not from_map and memory is not None and len(memory) >= 2:
        remembered, from_memory = reference_path([memory], yaw_rate, speed, cfg)
        if from_memory:
            path, corridors = remembered, [(memory, cfg.drivable_half_width)]
    if not (from_map or from_memory):
        leader_path = _follow_leader(agents, cfg)
        path = path if leader_path is None else leader_path
    on_lane = from_map or from_memory
    drivable = drivable_area(corridors, cfg) if on_lane else None
    # Without a lane there is nothing to be offset from: a shifted path would drift further each replan.
    offsets = cfg.lateral_offsets if on_lane else (0.0,)
    times = np.arange(0.0, cfg.horizon + 1e-9, cfg.step)
    agents = [AgentForecast(_padded(a.trajectory, len(times)), a.length, a.width, a.kind) for a in agents]
    agent_traces = [_agent_trace(a, times, cfg.clearance) for a in agents]
    targets = np.asarray(cfg.speed_fractions) * speed_limit
    # Proposal r drives offset r // F towards target speed r % F (F targets): rows [O * F].
    paths = [offset_sideways(path, offset) for offset in offsets]
    s, v, accel = _idm_rollouts(paths, agents, speed, targets, times, cfg)                  # [O * F, T]
    xy, heading = map(np.concatenate, zip(*(poses_along(shifted, along)
                                            for shifted, along in zip(paths, np.split(s, len(paths))))))
    proposals = Traces(times, xy[..., 0], xy[..., 1], heading, v, cfg.ego_length, cfg.ego_width)
    # Progress is the distance driven along the proposal's own path: measured along the
    # unshifted one, an offset to the inside of a curve would look further.
    progress = s[:, -1] / max(speed_limit * cfg.horizon, 1e-6)
    weighted = proposal_scores(proposals, agent_traces, drivable, progress, cfg.drivable_margin, ScoreConfig())
    best = None
    for row, (offset, target) in enumerate(itertools.product(offsets, targets)):
        # Prefer the lane centre on ties: PDM-Closed scores offsets the same way.
        score = weighted[row] - 1e-3 * abs(offset)
        if best is None or score > best[0]:
            best = (score, offset, float(target), xy[row], v[row], accel[row, 0], proposals.trace(row))
    score, offset, target, xy, v, acceleration, rollout = best
    if speed < cfg.emergency_brake_speed and time_to_contact(rollout, agent_traces) < cfg.emergency_brake_time:
        acceleration = -min(cfg.max_decel, speed / cfg.step)   # to a stop, never into reverse
    steering = pure_pursuit_steering(xy, speed, cfg.lookahead_min, cfg.lookahead_time, cfg.ego_length)
    return Plan(xy, v, float(acceleration), steering, float(score), offset, target, from_map,
                with_tail(path, cfg.memory_tail) if on_lane else None, from_memory)


def _follow_leader(agents: list[AgentForecast], cfg: PlannerConfig) -> np.ndarray | None:
    """Without a map: the path the vehicle ahead in the ego's lane took and will take (its
    observed positions ahead of the ego, then its forecast), if there is such a vehicle."""
    best, nearest = None, 40.0  # m: a farther leader says little about the ego's lane
    for agent in agents:
        if agent.history is None or agent.kind != "vehicle":
            continue
        now = agent.trajectory[0]
        if 0.0 < now[0] < nearest and abs(now[1]) < cfg.ego_width:
            trail = agent.history[agent.history[:, 0] > 1.0]
            best, nearest = np.vstack([[0.0, 0.0], trail, agent.trajectory]), now[0]
    if best is None:
        return None
    steps = np.linalg.norm(np.diff(best, axis=0), axis=1)
    best = best[np.r_[True, steps > 0.1]]
    return extended(best, cfg.path_length) if len(best) >= 2 else None


def _idm_rollouts(paths: list[np.ndarray], agents, speed, targets, times, cfg):
    """Arc length, speed and acceleration [P * F, T] along each of the P ``paths`` under IDM
    towards each of the F target speeds (rows path-major), braking for the agent in the
    corridor that asks most of it at each step. Every row's numbers are those of its own
    rollout: the rows only share the step loop."""
    count, steps = len(paths) * len(targets), len(times)
    s, v, accel = np.zeros((count, steps)), np.zeros((count, steps)), np.zeros((count, steps))
    v[:, 0] = speed
    # An agent that never comes within a corridor's half-width of any path's bounding box is never in
    # a corridor, and never brakes a rollout: it is left out before the projections.
    bounds = [(path.min(axis=0), path.max(axis=0)) for path in paths]
    agents = [a for a in agents if _near_any(a.trajectory, bounds, _corridor_half_width(a, cfg) + BOUNDS_SLACK)]
    if agents:
        half = np.array([_corridor_half_width(a, cfg) for a in agents])                          # [A]
        reach = np.array([(cfg.ego_length + a.length) / 2 for a in agents])                     # [A]
        trajectories = np.stack([a.trajectory for a in agents])                                  # [A, T, 2]
        along, in_corridor = [], []
        for path in paths:
            path_along, lateral = _project(shapely.LineString(path), trajectories)                # [A, T]
            path_along, lateral = _yield_to_walkers(agents, path_along, lateral, half)
            along.append(path_along)
            in_corridor.append(np.abs(lateral) < half[:, None])
        # [T, P * F, A]: each path's agents repeated for its F rows, out of the step loop.
        along_t, in_corridor = (np.repeat(np.stack(x).transpose(2, 0, 1), len(targets), axis=1)
                                for x in (along, in_corridor))
        agent_speed_t = np.diff(along_t, axis=0, append=along_t[-1:]) / cfg.step
    braking = 2 * np.sqrt(cfg.idm_accel * cfg.idm_comfort_decel)
    target_floor = np.tile(np.maximum(targets, 0.1), len(paths))                               # [P * F]
    for k in range(steps - 1):
        interaction = np.zeros(count)
        if agents:
            ahead = along_t[k] - s[:, k, None]                                             # [R, A]
            gap = np.where(in_corridor[k] & (ahead > 0), ahead - reach, np.inf)            # [R, A]
            closing = v[:, k, None] - agent_speed_t[k]                                     # [R, A]
            desired = cfg.idm_min_gap + np.maximum(0.0, v[:, k, None] * cfg.idm_time_headway + v[:, k, None] * closing
                                                   / braking)                              # [R, A]
            with np.errstate(divide="ignore"):
                pressure = np.where(np.isfinite(gap), (desired / np.maximum(gap, 0.1)) ** 2, 0.0)  # [R, A]
            # Every agent in the corridor, not only the nearest: a faster car just ahead in the
            # next lane hid a slow one farther along the offset path (fresh seed 7500223).
            interaction = pressure.max(axis=1)                                             # [R]
        free = 1.0 - (v[:, k] / target_floor) ** cfg.idm_delta
        accel[:, k] = np.clip(cfg.idm_accel * (free - interaction), -cfg.max_decel, cfg.idm_accel)
        v[:, k + 1] = np.maximum(0.0, v[:, k] + accel[:, k] * cfg.step)
        # The acceleration that reaches that speed: braking stops at standstill, never reverses.
        accel[:, k] = (v[:, k + 1] - v[:, k]) / cfg.step
        s[:, k + 1] = s[:, k] + 0.5 * (v[:, k] + v[:, k + 1]) * cfg.step
    accel[:, -1] = accel[:, -2] if steps > 1 else 0.0
    return s, v, accel


def _corridor_half_width(agent: AgentForecast, cfg: PlannerConfig) -> float:
    """m from a path within which ``agent`` is in the ego's corridor on it."""
    return (cfg.ego_width + agent.width) / 2 + cfg.corridor_margin


def _near_any(trajectory: np.ndarray, bounds: list, margin: float) -> bool:
    """Whether a point of ``trajectory`` [T, 2] lies within ``margin`` (per axis) of one of the
    boxes ``bounds``, each ``(low [2], high [2])``."""
    return any(((trajectory >= low - margin) & (trajectory <= high + margin)).all(axis=1).any()
               for low, high in bounds)


def _yield_to_walkers(agents, along: np.ndarray, lateral: np.ndarray, half: np.ndarray):
    """``along``, ``lateral`` [A, T] with each pedestrian forecast to step into the corridor
    within the horizon standing where it steps in from now until then: the ego yields to a
    walker about to cross instead of driving on until the walker is in front of it (fresh
    seeds 5300000 + 500: episode 5300011 reached a crossing at 16 m/s as two walkers stepped
    onto it, 27 m ahead, and could not stop at 5 m/s^2)."""
    along, lateral = along.copy(), lateral.copy()
    for a, agent in enumerate(agents):
        inside = np.abs(lateral[a]) < half[a]
        if agent.kind != "pedestrian" or not inside.any():
            continue
        steps_in = int(np.argmax(inside))
        along[a, :steps_in], lateral[a, :steps_in] = along[a, steps_in], lateral[a, steps_in]
    return along, lateral


def _project(line, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along ``line`` (a shapely LineString) of each of ``points`` [..., 2] and its
    distance from the line, both [...]."""
    flat = shapely.points(points.reshape(-1, 2))
    along = shapely.line_locate_point(line, flat)
    lateral = shapely.distance(flat, shapely.line_interpolate_point(line, along))
    return along.reshape(points.shape[:-1]), lateral.reshape(points.shape[:-1])


def _padded(trajectory: np.ndarray, n: int) -> np.ndarray:
    """The first n points, extended past a short forecast by its last velocity."""
    trajectory = np.asarray(trajectory, dtype=np.float64)[:n]
    if len(trajectory) < n:
        velocity = trajectory[-1] - trajectory[-2] if len(trajectory) > 1 else np.zeros(2)
        extra = trajectory[-1] + velocity * np.arange(1, n - len(trajectory) + 1)[:, None]
        trajectory = np.vstack([trajectory, extra])
    return trajectory


def _agent_trace(agent: AgentForecast, times: np.ndarray, clearance: float = 0.0) -> Trace:
    """The agent's forecast as the metrics' ``Trace``, its box grown by ``clearance`` on every
    side: heading and speed from its steps."""
    trajectory = agent.trajectory
    delta = np.gradient(trajectory, axis=0)
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    speed = np.hypot(delta[:, 0], delta[:, 1]) / (times[1] - times[0])
    return Trace(times, trajectory[:, 0], trajectory[:, 1], heading, speed, agent.length + 2 * clearance,
                 agent.width + 2 * clearance, kind=agent.kind)
