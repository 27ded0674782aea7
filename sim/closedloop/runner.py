"""The suite's driver for ``MapClosedLoopEnv``: the planner as one client of the environment."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
from tqdm import tqdm

from sim.closedloop.env import ClosedLoopConfig, MapClosedLoopEnv
from sim.closedloop.map_consistency import CONSISTENCY_KEYS
from sim.closedloop.planner import AgentForecast, PlannerConfig, plan
from vmn.geometry import world_to_ego_xy
from vmn.parallel import forked_imap
from vmn.stats import bootstrap_ci

TRACE_MAP_EVERY = 20  # steps between the maps a trace plot keeps
TRACE_FRAME_EVERY = 5  # steps between the snapshots an animation of the trace shows
SUMMARY_KEYS = ("score", "at_fault_collisions", "drivable_area_compliance", "progress", "min_ttc",
                "collisions_per_km", "off_road_time", "ttc", "comfort", "speed_limit",
                "driving_direction_compliance", "making_progress")


def agents_in_ego_frame(observation: dict, step: float) -> list[AgentForecast]:
    """Each forecast agent's most likely future, from its current position, in the ego frame."""
    pose = observation["ego_pose"]
    tracks = {t.track_id: t for t in observation["tracks"]}
    agents = []
    for track_id, forecast in observation["forecasts"].items():
        track = tracks[track_id]
        now = np.array([track.x[-1], track.y[-1]])
        history = world_to_ego_xy(np.c_[track.x, track.y][track.valid], pose)
        best = forecast.trajectories[int(np.argmax(forecast.probabilities))]
        world = np.vstack([now, best])
        times = np.r_[0.0, forecast.timestamps - forecast.timestamps[0] + step] \
            if forecast.timestamps is not None else np.arange(len(world)) * step
        samples = np.arange(0.0, times[-1] + 1e-9, step)
        resampled = np.stack([np.interp(samples, times, world[:, 0]), np.interp(samples, times, world[:, 1])], axis=1)
        kind = "pedestrian" if track.agent_type == "pedestrian" else "vehicle"
        agents.append(AgentForecast(world_to_ego_xy(resampled, pose), track.length, track.width, kind, history))
    return agents


def drive_episode(env: MapClosedLoopEnv, seed: int, planner: PlannerConfig | None = None,
                  options: dict | None = None, trace: dict | None = None) -> dict:
    """One episode with the suite's planner; returns the episode's metrics (plus ``used_map``
    and ``used_memory``, the fractions of steps planned on a lane from that step's map or
    from the lane remembered from an earlier one, and the ego's final speed).

    ``trace``, if given, is filled for plotting: the ego's world positions, the maps it
    saw (world frame, every ``TRACE_MAP_EVERY`` steps), the scene's true static map, and
    ``frames``: every ``TRACE_FRAME_EVERY`` steps a snapshot for an animation (the time,
    the ego's and the other road users' boxes, the map the planner saw, world frame).
    """
    planner = PlannerConfig() if planner is None else planner
    observation, info = env.reset(seed=seed, options=options)
    used_map, used_memory, planning = [], [], 0.0
    lane_memory = None  # [N, 2] world frame: the last lane path the planner drove on
    if trace is not None:
        trace.update(ego=[], seen=[], frames=[], static=env.static, scenario=info["scenario"], seed=seed)
    step = 1.0 / env.config.hz
    speed_limit = info["speed_limit"]
    while True:
        speed, yaw_rate = observation["ego"][0], observation["ego"][1]
        pose = observation["ego_pose"]
        started = time.perf_counter()
        memory = None if lane_memory is None else world_to_ego_xy(lane_memory, pose)
        chosen = plan(observation["map"], agents_in_ego_frame(observation, step), speed, speed_limit, yaw_rate,
                      planner, memory)
        if chosen.reference is not None:
            lane_memory = chosen.reference @ pose[:2, :2].T + pose[:2, 3]
        planning += time.perf_counter() - started
        used_map.append(chosen.used_map)
        used_memory.append(chosen.used_memory)
        if trace is not None:
            trace["ego"].append(pose[:2, 3].copy())
            steps = len(trace["ego"])
            if steps % TRACE_FRAME_EVERY == 1 or steps % TRACE_MAP_EVERY == 1:
                seen = [] if observation["map"] is None else \
                    [(e.label, e.points @ pose[:2, :2].T + pose[:2, 3]) for e in observation["map"].elements]
                if steps % TRACE_MAP_EVERY == 1:
                    trace["seen"] += seen
                if steps % TRACE_FRAME_EVERY == 1:
                    trace["frames"].append(_snapshot(observation, seen, step * (steps - 1), planner))
        observation, _, crashed, finished, info = env.step([chosen.acceleration, chosen.steering])
        if crashed or finished:
            seconds = {**env.timings, "planner": planning}
            return {"scenario": info["scenario"], "seed": seed, **info["metrics"],
                    "used_map": float(np.mean(used_map)), "used_memory": float(np.mean(used_memory)),
                    "final_speed": float(observation["ego"][0]),
                    "steps": len(used_map), "seconds": seconds}


def _snapshot(observation: dict, seen: list, time_s: float, planner: PlannerConfig) -> dict:
    """One animation frame: boxes ``(x, y, heading, length, width, kind)`` at this step."""
    pose = observation["ego_pose"]
    ego = (pose[0, 3], pose[1, 3], float(np.arctan2(pose[1, 0], pose[0, 0])), planner.ego_length, planner.ego_width,
           "ego")
    others = []
    for track in observation["tracks"]:
        last = np.flatnonzero(track.valid)
        if len(last):
            i = last[-1]
            others.append((track.x[i], track.y[i], track.heading[i], track.length, track.width, track.agent_type))
    return {"time": time_s, "boxes": [ego] + others, "seen": seen}


def drive_episodes(config: ClosedLoopConfig, seeds, forecaster=None, planner: PlannerConfig | None = None,
                   map_model=None, sensors=None, workers: int = 1, trace_seeds=(), progress: bool = True):
    """Yield ``(metrics, trace or None)`` for each episode seed, in order; a trace (see
    ``drive_episode``) for the seeds in ``trace_seeds``. With ``workers`` > 1 the episodes are
    driven in that many forked processes, each with its own environment; every episode is
    seeded on its own, so the results are those of one process."""
    traced = set(trace_seeds)
    jobs = [(config.map_source, seed, seed in traced) for seed in seeds]
    yield from _drive_jobs({config.map_source: (config, forecaster)}, jobs, planner, map_model, sensors, workers,
                           f"closed loop ({config.map_source})", progress)


def run_closed_loop(config: ClosedLoopConfig, episodes: int, seed: int = 0, forecaster=None,
                    planner: PlannerConfig | None = None, progress: bool = True, map_model=None,
                    sensors=None, workers: int = 1) -> dict:
    """Episodes ``seed .. seed + episodes - 1``; returns per-episode metrics and their means."""
    results = [result for result, _ in drive_episodes(config, range(seed, seed + episodes), forecaster, planner,
                                                      map_model, sensors, workers, progress=progress)]
    return {"summary": summarize(results), "episodes": results}


def run_closed_loop_settings(settings: dict, episodes: int, seed: int = 0, planner: PlannerConfig | None = None,
                             progress: bool = True, map_model=None, sensors=None, workers: int = 1,
                             done: dict | None = None, on_result: Callable[[str, dict], None] | None = None) -> dict:
    """``run_closed_loop`` for several settings (name -> ``(config, forecaster)``) on the same
    episodes, all in one pool of workers: a setting's slowest episodes overlap the next
    setting's instead of leaving a worker idle, and each worker starts once. The results
    are those of one ``run_closed_loop`` per setting.

    ``done``: ``{(setting name, episode seed): result}`` of episodes an interrupted run already
    drove, kept instead of driven again; ``on_result(name, result)`` is called as each episode
    driven here ends (``sim/closedloop/progress.py`` keeps them on disk)."""
    done = {} if done is None else done
    seeds = range(seed, seed + episodes)
    jobs = [(name, episode, False) for name in settings for episode in seeds if (name, episode) not in done]
    found = dict(done)
    for (name, episode, _), (result, _) in zip(jobs, _drive_jobs(settings, jobs, planner, map_model, sensors,
                                                                 workers, "closed loop", progress)):
        found[name, episode] = result
        if on_result is not None:
            on_result(name, result)
    results = {name: [found[name, episode] for episode in seeds] for name in settings}
    return {name: {"summary": summarize(kept), "episodes": kept} for name, kept in results.items()}


def _drive_jobs(settings: dict, jobs: list, planner, map_model, sensors, workers: int, desc: str, progress: bool):
    """Yield ``(metrics, trace or None)`` for each job ``(setting name, seed, keep trace)``, in order,
    driven in ``workers`` processes (``vmn.parallel``), each with a ``_Driver`` of its own."""
    driver = _Driver(settings, map_model, sensors, planner)
    try:
        yield from tqdm(forked_imap(_Driver.__call__, driver, jobs, workers), total=len(jobs), desc=desc,
                        disable=not progress)
    finally:
        driver.close()


class _Driver:
    """Drives one job at a time, in an environment for its setting, made when the setting's
    first job comes (a setting whose jobs are split between workers gets one in each)."""

    def __init__(self, settings: dict, map_model, sensors, planner: PlannerConfig | None):
        self.settings, self.map_model, self.sensors, self.planner = settings, map_model, sensors, planner
        self.envs: dict[str, MapClosedLoopEnv] = {}

    def __call__(self, job: tuple[str, int, bool]) -> tuple[dict, dict | None]:
        name, seed, keep_trace = job
        if name not in self.envs:   # jobs come setting by setting: the last setting's env is done with
            self.close()
            config, forecaster = self.settings[name]
            self.envs[name] = MapClosedLoopEnv(config, forecaster, self.map_model, self.sensors)
        trace = {} if keep_trace else None
        return drive_episode(self.envs[name], seed, self.planner, trace=trace), trace

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def summarize(results: list[dict], seed: int = 0) -> dict:
    """Means over episodes (collisions summed), with bootstrap intervals of the score and progress;
    ``consistency``: the means of the episodes' map consistency (``summarize_consistency``)."""
    summary = {key: float(np.mean([r[key] for r in results])) for key in SUMMARY_KEYS}
    summary["at_fault_collisions"] = int(sum(r["at_fault_collisions"] for r in results))
    summary["other_collisions"] = int(sum(r["other_collisions"] for r in results))
    summary["episodes"] = len(results)
    summary["consistency"] = summarize_consistency(results)
    summary["ci95"] = {key: list(bootstrap_ci([r[key] for r in results], seed=seed)) for key in ("score", "progress")}
    return summary


def summarize_consistency(results: list[dict]) -> dict:
    """Per entry of an episode's ``consistency`` (``sim.closedloop.map_consistency.map_consistency``): its mean
    over the episodes that have it (None where none has), and ``num_pairs`` summed."""
    found = [r["consistency"] for r in results if r.get("consistency")]
    summary = {}
    for key in CONSISTENCY_KEYS:
        values = [c[key] for c in found if c.get(key) is not None]
        summary[key] = float(np.mean(values)) if values else None
    summary["num_pairs"] = int(sum(c.get("num_pairs", 0) for c in found))
    return summary
