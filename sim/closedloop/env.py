"""``vmnbench/MapClosedLoop-v0``: highway-env driving where the policy sees only the map under test.

Each step (10 Hz) the environment extracts the ground-truth map around the ego,
turns it into the map under test (``gt``, ``perturbed`` by a named perturbation,
or ``none``), forecasts the agents around the ego from their observed histories
and that map, and returns

    observation = {"ego": [speed, yaw_rate, x, y, heading] (world frame, y up),
                   "map": VectorMap | None (ego frame), "forecasts": {track_id: Forecast} (world frame),
                   "tracks": [AgentTrack] (observed histories, world frame), "ego_pose": 4 x 4}

The action is ``[acceleration m/s^2, steering rad]`` in the suite's frame (left
turns positive); it is converted once to highway-env's normalized, y-down
``ContinuousAction``. When the episode ends, ``info["metrics"]`` holds the
closed-loop score and all its terms (``sim.closedloop.metrics``), with the
progress of an IDM driver in the same scenario as the reference.

This module owns the environment's config, its observations, stepping, and the history of
every road user's states (``AgentState``) that tracks and the score are read from; the
scenes it drives in (roads, traffic, pedestrians, the ego's route and the IDM reference) are
built by ``sim.closedloop.scenes``, a perturbed map under test by ``sim.closedloop.perturbed_map``,
and the consistency of the maps the planner saw is scored by ``sim.closedloop.map_consistency``.

``observation_space`` declares all five keys (the suite's types through
``sim.closedloop.spaces``), and the environment passes gymnasium's ``check_env``.
``import sim`` registers it (``sim/__init__.py``), as ``import highway_env`` does its own.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from sim.closedloop.map_consistency import map_consistency
from sim.closedloop.metrics import closed_loop_score
from sim.closedloop.perturbed_map import perturbed_map
from sim.closedloop.scenes import (
    EGO_ACCELERATION_RANGE,
    PROCEDURAL_SCENARIOS,
    SCENARIOS,
    Walkers,
    ego_route,
    idm_reference_progress,
    lane_areas,
    make_highway,
    place_stopped_car,
)
from sim.closedloop.spaces import ForecastsSpace, MapSpace, TracksSpace
from sim.closedloop.trace import Trace
from sim.gt_map import MapExtractor
from sim.static_map import build_static_map
from vmn.protocol import keep_classes
from vmn.types import MAX_COORDINATE, AgentTrack, Forecast, VectorMap, Window

HISTORY_STEPS = 11   # observed steps in a track, the current one included
#: Stages whose seconds an episode accumulates in ``env.timings`` (the planner is the client's).
TIMED_STAGES = ("simulation", "map", "sensors", "map_model", "forecast", "consistency")
# m/s: highway-env holds a vehicle's speed to 40 m/s (Vehicle.MAX_SPEED), overshooting by at most
# one step of the action's 5 m/s^2.
MAX_EGO_SPEED = 50.0
#: ``ClosedLoopConfig.perturbation_draws``: how a perturbed map's error is drawn over an episode.
PERTURBATION_DRAWS = ("episode", "coherent", "flickering")


@dataclass
class ClosedLoopConfig:
    scenarios: tuple[str, ...] = ("highway", "merge")
    duration_s: float = 15.0
    hz: float = 10.0
    lanes: int = 3
    vehicles_count: int = 20
    vehicles_density: float = 1.5
    map_source: str = "gt"                   # gt | perturbed | pred | none
    perturbation: str = "lateral_shift"      # with map_source = perturbed (forecasting.perturb)
    strength: float = 0.0                    # with map_source = perturbed: must be set above 0
    # With map_source = perturbed: how the error is drawn over an episode (PERTURBATION_DRAWS):
    # "episode": ``perturb``'s draws from the episode seed, every step (a shift keeps its sign; an
    #   element-wise error follows the element list, which changes as elements come into view);
    # "coherent": ``perturb_coherent`` seeded by the episode, tied to the world: the same error at
    #   every perception update (for lateral_shift, draw for draw the "episode" map);
    # "flickering": the same kind of world-tied error drawn anew at every perception update
    #   (seeded by the episode and the update), held still in the world in between.
    perturbation_draws: str = "episode"
    window_x: tuple[float, float] = (-30.0, 30.0)
    window_y: tuple[float, float] = (-15.0, 15.0)
    simplify_tolerance: float = 0.1
    perception_radius: float = 100.0         # m around the ego in which agents are tracked and forecast
    # The classes the map under test keeps: the mapper's, so that gt and pred maps compare like
    # for like (the planner derives lane centres when there are no centerline elements).
    map_classes: tuple[str, ...] = ("ped_crossing", "divider", "boundary")
    # With map_source = "pred": run the map model every N steps; in between, the last
    # predicted map is moved into the current ego frame (as a stack would do with odometry).
    # Also the steps at which a flickering perturbation redraws its error, and at which the map the
    # planner sees is sampled for the episode's map consistency.
    perception_every: int = 5
    # Procedural roads: mid-block crossings and how often a walker steps onto each.
    crossings_per_km: float = 10.0
    pedestrians_per_crossing_min: float = 4.0


@dataclass(frozen=True)
class AgentState:
    """One road user at one step of an episode, as the environment records it (world frame, y up)."""

    time: float        # s since the episode's start
    x: float           # m
    y: float           # m
    heading: float     # rad, counterclockwise from +x
    speed: float       # m/s
    length: float      # m
    width: float       # m
    is_ego: bool
    kind: str          # vehicle | pedestrian

    def kinematics(self) -> tuple[float, float, float, float, float]:
        """``(time, x, y, heading, speed)``: one row of a track's or a trace's table."""
        return self.time, self.x, self.y, self.heading, self.speed


def observation_space(config: ClosedLoopConfig) -> gym.spaces.Dict:
    """The five keys of an observation (see the module docstring): ``ego`` and ``ego_pose`` as
    boxes, the suite's types as ``sim.closedloop.spaces``."""
    coordinate = MAX_COORDINATE   # m: beyond it, the suite's types refuse a coordinate
    ego_bound = np.array([MAX_EGO_SPEED, np.pi * config.hz, coordinate, coordinate, np.pi])
    pose_bound = np.ones((4, 4))
    pose_bound[:2, 3] = coordinate
    return gym.spaces.Dict({
        "ego": gym.spaces.Box(-ego_bound, ego_bound, dtype=np.float64),
        "map": MapSpace(present=config.map_source != "none"),
        "forecasts": ForecastsSpace(),
        "tracks": TracksSpace(),
        "ego_pose": gym.spaces.Box(-pose_bound, pose_bound, dtype=np.float64),
    })


class ConstantVelocity:
    """A forecaster with ``forecasting.load_model``'s ``predict`` signature that extrapolates."""

    uses_map = False

    def __init__(self, horizon_s: float = 3.0, dt: float = 0.1):
        self.steps = np.arange(1, int(round(horizon_s / dt)) + 1) * dt

    def predict(self, tracks, vector_map=None, ego_pose=None) -> list[Forecast]:
        out = []
        for track in tracks:
            last = np.flatnonzero(track.valid)[-1]
            direction = np.array([np.cos(track.heading[last]), np.sin(track.heading[last])])
            points = np.array([track.x[last], track.y[last]]) + track.speed[last] * self.steps[:, None] * direction
            out.append(Forecast(points[None], np.ones(1), track.timestamps[last] + self.steps))
        return out


class MapClosedLoopEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: ClosedLoopConfig | None = None, forecaster=None, map_model=None, sensors=None):
        """``config`` defaults to ``ClosedLoopConfig()``. ``map_model`` (a VectorMapNet) and
        ``sensors`` (a ``sim.config.SensorConfig``) are needed for ``map_source = "pred"``: the
        model then maps the live sensor frames."""
        config = ClosedLoopConfig() if config is None else config
        self.config = config
        self.fallback = ConstantVelocity()
        self.forecaster = forecaster or self.fallback
        if config.map_source not in ("gt", "perturbed", "none", "pred"):
            raise ValueError(f"map_source: expected gt, perturbed, pred or none, got {config.map_source!r}")
        if config.map_source == "pred" and (map_model is None or sensors is None):
            raise ValueError("map_source 'pred' needs a map model and a sensor config")
        if config.perception_every < 1:
            raise ValueError(f"perception_every: expected at least 1 step, got {config.perception_every}")
        if config.perturbation_draws not in PERTURBATION_DRAWS:
            raise ValueError(f"perturbation_draws: expected one of {', '.join(PERTURBATION_DRAWS)}, "
                             f"got {config.perturbation_draws!r}")
        if config.map_source == "perturbed":
            from forecasting.perturb import COHERENT_PERTURBATIONS, check_perturbation

            check_perturbation(config.perturbation, config.strength)
            if config.perturbation_draws != "episode" and config.perturbation not in COHERENT_PERTURBATIONS:
                raise ValueError(f"perturbation_draws {config.perturbation_draws!r}: {config.perturbation!r} has "
                                 f"no world-tied variant; expected one of {', '.join(COHERENT_PERTURBATIONS)}")
            if not config.strength > 0:
                raise ValueError(f"map_source 'perturbed' needs a strength above 0 (closed_loop.strength, or "
                                 f"closed-loop --strength), got {config.strength}: at 0 it is the ground-truth map")
        self.map_model, self.sensors = map_model, sensors
        unknown = [s for s in config.scenarios if s not in SCENARIOS]
        if unknown:
            raise ValueError(f"scenarios: unknown {unknown[0]!r}; expected some of {', '.join(SCENARIOS)}")
        self.window = Window(*config.window_x, *config.window_y)
        low, high = EGO_ACCELERATION_RANGE
        self.action_space = gym.spaces.Box(np.array([low, -np.pi / 4]), np.array([high, np.pi / 4]), dtype=np.float64)
        self.observation_space = observation_space(config)
        self.highway = None

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        seed = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else seed
        self.scenario = self.config.scenarios[seed % len(self.config.scenarios)]
        self.highway, scene = make_highway(self.scenario, self.config, seed)
        self.speed_limit = scene.speed_limit
        self.episode_seed = seed
        self.timings = dict.fromkeys(TIMED_STAGES, 0.0)
        env = self.highway.unwrapped
        if options and options.get("stopped_car_ahead"):
            place_stopped_car(env, float(options["stopped_car_ahead"]))
        crossings = self.config.crossings_per_km if self.scenario in PROCEDURAL_SCENARIOS else 0.0
        self.static = build_static_map(scene, np.random.default_rng(seed), crossings, 0.0, 0.0,
                                       paint=self.config.map_source == "pred")   # the sensors' alone
        self.walkers = Walkers(self.static, self.config, seed)
        self.extractor = MapExtractor(self.static, self.window, self.config.simplify_tolerance)
        self.perception, self.last_prediction = None, None
        # (map given to the planner, ground-truth map, pose) at every perception update.
        self.seen: list[tuple[VectorMap, VectorMap, np.ndarray]] = []
        if self.config.map_source == "pred":
            from sim.closedloop.perception import LivePerception

            self.perception = LivePerception(self.static, self.extractor, self.sensors, seed)
        self.drivable = self.static.drivable()
        self.lane_areas = lane_areas(env.road.network, self.static)
        self.route = ego_route(env)
        self.reference_progress = idm_reference_progress(self.scenario, self.config, seed, self.route)
        self.step_index, self.time = 0, 0.0
        # Each road user's states, keyed by id() in order of first appearance.
        self.history: dict[int, list[AgentState]] = {}
        self._record()
        return self._observation(), {"scenario": self.scenario, "speed_limit": self.speed_limit}

    def step(self, action):
        acceleration, steering = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low,
                                         self.action_space.high)
        low, high = EGO_ACCELERATION_RANGE
        # ContinuousAction maps [-1, 1] onto its acceleration range; highway-env's y is down.
        normalized = np.array([np.interp(acceleration, (low, high), (-1.0, 1.0)), -steering / (np.pi / 4)])
        env = self.highway.unwrapped
        clock = time.perf_counter()
        # Stepping the road directly, as highway-env's own step does, without its task rewards
        # (some of which assume discrete actions).
        env.action_type.act(normalized)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env.road.act()
            env.road.step(1.0 / self.config.hz)
        self.walkers.step(env.road, env.vehicle, 1.0 / self.config.hz)
        crashed = env.vehicle.crashed
        self._lap("simulation", clock)
        self.step_index += 1
        self.time = self.step_index / self.config.hz
        self._record()
        done = bool(crashed) or self.time >= self.config.duration_s - 1e-9
        info = {"scenario": self.scenario, "speed_limit": self.speed_limit}
        if done:
            info["metrics"] = self.metrics()
        return self._observation(), 0.0, bool(crashed), done and not crashed, info

    def metrics(self) -> dict:
        """The closed-loop score and its terms, and ``consistency``: ``map_consistency`` of the maps
        the planner saw."""
        ego, agents = self._traces()
        result = closed_loop_score(ego, agents, self.drivable, self.route, self.reference_progress,
                                   self.speed_limit, crashed=bool(self.highway.unwrapped.vehicle.crashed),
                                   lane_areas=self.lane_areas)
        clock = time.perf_counter()
        result["consistency"] = map_consistency(self.seen, self.config.map_classes)
        self._lap("consistency", clock)
        return result

    def ego_pose(self) -> np.ndarray:
        vehicle = self.highway.unwrapped.vehicle
        return _pose(vehicle.position[0], -vehicle.position[1], -vehicle.heading)

    def ground_truth_map(self) -> VectorMap:
        return self.extractor.extract(self.ego_pose(), f"{self.scenario}/{self.step_index:06d}")

    def _observation(self) -> dict:
        clock = time.perf_counter()
        pose = self.ego_pose()
        update = self.step_index % self.config.perception_every == 0   # a perception update
        if self.perception is not None:
            if update or self.last_prediction is None:
                frame_id = f"{self.scenario}/{self.step_index:06d}"
                frame = self.perception.frame(pose, self._other_vehicles(), frame_id, self.time)
                clock = self._lap("sensors", clock)
                self.last_prediction = (self.map_model.predict(frame), pose)
                clock = self._lap("map_model", clock)
                truth = frame.gt_map
            vector_map = keep_classes(_moved(*self.last_prediction, pose), self.config.map_classes)
        else:
            truth = self.ground_truth_map()
            vector_map = self._map_under_test(truth)
        if update and vector_map is not None:
            self.seen.append((vector_map, keep_classes(truth, self.config.map_classes), pose))
        clock = self._lap("map", clock)
        tracks = self._tracks(pose)
        forecasts = {}
        # A learned forecaster needs a full history; agents seen for less are extrapolated.
        ready = [t for t in tracks if len(t.timestamps) >= HISTORY_STEPS]
        short = [t for t in tracks if len(t.timestamps) < HISTORY_STEPS]
        usable = vector_map if getattr(self.forecaster, "uses_map", False) else None
        for group, forecaster in ((ready, self.forecaster), (short, self.fallback)):
            if group:
                for track, forecast in zip(group, forecaster.predict(group, usable, pose)):
                    if track.track_id != "ego":
                        forecasts[track.track_id] = forecast
        tracks = [t for t in tracks if t.track_id != "ego"]
        self._lap("forecast", clock)
        vehicle = self.highway.unwrapped.vehicle
        yaw_rate = self._yaw_rate()
        ego = np.array([vehicle.speed, yaw_rate, pose[0, 3], pose[1, 3], np.arctan2(pose[1, 0], pose[0, 0])])
        return {"ego": ego, "map": vector_map, "forecasts": forecasts, "tracks": tracks, "ego_pose": pose}

    def _map_under_test(self, gt: VectorMap) -> VectorMap | None:
        if self.config.map_source == "none":
            return None
        gt = keep_classes(gt, self.config.map_classes)
        if self.config.map_source == "perturbed":
            return perturbed_map(gt, self.config, self.episode_seed, self.step_index, self.ego_pose())
        return gt

    def _lap(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        self.timings[stage] += now - since
        return now

    def _other_vehicles(self) -> np.ndarray:
        """[V, 5] world x, y, heading, length, width of the vehicles other than the ego."""
        env = self.highway.unwrapped
        rows = [(v.position[0], -v.position[1], -v.heading, v.LENGTH, v.WIDTH)
                for v in env.road.vehicles if v is not env.vehicle]
        return np.array(rows, dtype=np.float64).reshape(-1, 5)

    def _record(self) -> None:
        """Every road user's state now, added to its history (highway-env's y down turned up)."""
        env = self.highway.unwrapped
        agents = [(v, "vehicle") for v in env.road.vehicles] + [(p, "pedestrian") for p in self.walkers.walking]
        for agent, kind in agents:
            self.history.setdefault(id(agent), []).append(AgentState(
                time=self.time, x=agent.position[0], y=-agent.position[1], heading=-agent.heading,
                speed=agent.speed, length=agent.LENGTH, width=agent.WIDTH, is_ego=agent is env.vehicle, kind=kind))

    def _tracks(self, pose: np.ndarray) -> list[AgentTrack]:
        """Observed histories (last ``HISTORY_STEPS``) of the ego (track ``ego``) and of the agents
        near it, world frame. The forecaster sees the ego as everyone's neighbour, as in training."""
        tracks = []
        ego_xy = pose[:2, 3]
        # Numbered in order of first appearance, not by id(), so that a seed gives the same ids.
        for number, states in enumerate(self.history.values()):
            last = states[-1]
            gone = last.time < self.time - 1e-9
            far = not last.is_ego and np.hypot(last.x - ego_xy[0], last.y - ego_xy[1]) > self.config.perception_radius
            if gone or len(states) < 2 or far:
                continue
            recent = np.array([state.kinematics() for state in states[-HISTORY_STEPS:]])
            kind = "ego" if last.is_ego else "pedestrian" if last.kind == "pedestrian" else "car"
            prefix = "ped" if kind == "pedestrian" else "veh"
            tracks.append(AgentTrack("ego" if last.is_ego else f"{prefix}-{number}", kind, recent[:, 0],
                                     recent[:, 1], recent[:, 2], recent[:, 3], recent[:, 4], last.length, last.width,
                                     np.ones(len(recent), dtype=bool)))
        return tracks

    def _yaw_rate(self) -> float:
        states = next(states for states in self.history.values() if states[-1].is_ego)
        if len(states) < 2:
            return 0.0
        return float(np.angle(np.exp(1j * (states[-1].heading - states[-2].heading))) * self.config.hz)

    def _traces(self) -> tuple[Trace, list[Trace]]:
        times = np.arange(self.step_index + 1) / self.config.hz
        ego, agents = None, []
        for states in self.history.values():
            table = np.full((len(times), 5), np.nan)   # the columns of AgentState.kinematics
            for state in states:
                table[int(round(state.time * self.config.hz))] = state.kinematics()
            valid = ~np.isnan(table[:, 0])
            table = np.nan_to_num(table)
            first = states[0]
            trace = Trace(times, table[:, 1], table[:, 2], table[:, 3], table[:, 4], first.length, first.width, valid,
                          kind=first.kind)
            if first.is_ego:
                ego = trace
            else:
                agents.append(trace)
        return ego, agents

    def close(self):
        if self.highway is not None:
            self.highway.close()


def _moved(vector_map: VectorMap, pose_then: np.ndarray, pose_now: np.ndarray) -> VectorMap:
    """A map predicted at ``pose_then`` in the ego frame of ``pose_now``, clipped to its window."""
    from vmn.geometry import clip_polyline
    from vmn.types import MapElement

    if np.array_equal(pose_then, pose_now):
        return vector_map
    now_from_then = np.linalg.inv(pose_now) @ pose_then
    rotation, translation = now_from_then[:2, :2], now_from_then[:2, 3]
    elements = []
    for element in vector_map.elements:
        moved = element.points @ rotation.T + translation
        for piece in clip_polyline(moved, vector_map.window, closed_as_polygon=element.label == "ped_crossing"):
            elements.append(MapElement(element.label, piece, element.score))
    return VectorMap(vector_map.frame_id, elements, vector_map.window)


def _pose(x: float, y: float, heading: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
    pose[:2, 3] = x, y
    return pose
