"""Forecasting samples: (frame, agent) pairs cut from agent tracks, in the agent's frame.

For every frame and every non-ego agent inside the frame's perception window
with its current step observed, enough observed history, and a complete future,
``extract_samples`` builds one ``ForecastSample``:

- history: ``history_steps`` steps up to and including the current one (1 s at
  10 Hz by default), with a validity mask;
- future: ``future_steps`` steps after it (3 s), all observed;
- neighbours: the other agents (the ego included) within ``neighbor_radius`` of
  the agent at the current step, their histories on the same time grid;
- map: the ego's map of that frame, from a ``MapSource``, moved into the agent frame
  (``None`` when the source is ``none``).

The agent frame: origin at the agent's current position, x along its heading.
Times are matched by timestamp (within half a step), never by index.

Training can cut more samples than there are frames: a frame's tracks span a
few seconds around its timestamp and the map is static in the world, so a
sample can also be cut at ``frame.timestamp - k * dt`` (``time_offsets_steps``,
set from ``[forecast_data] train_offsets_steps``) with the same frame's map.
Validation and test samples are always cut at the frame times only, so their
numbers do not depend on this option.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Iterable, Sequence

import numpy as np

from forecasting.transforms import apply, invert, se2, se2_from_pose, wrap_angle
from forecasting.transforms import transform_map
from vmn.types import AgentTrack, Frame, VectorMap


@dataclass
class ForecastDataConfig:
    """The ``[forecast_data]`` table: how samples are cut."""

    history_steps: int = 11          # 1 s at 10 Hz, the current step included
    future_steps: int = 30           # 3 s at 10 Hz
    dt: float = 0.1                  # seconds between steps
    min_history_steps: int = 2       # observed history steps needed (velocity needs two)
    neighbor_radius: float = 30.0    # metres from the agent at the current step
    max_neighbors: int = 8           # nearest ones kept
    # Training only (see the module docstring): cut training samples at frame.timestamp - k * dt
    # for every k listed, 0 being the frame time. Frames are 2 Hz keyframes of 10 Hz tracks, so
    # k = 1..4 are new times between frames; k = 5 would repeat the previous frame's time.
    train_offsets_steps: tuple[int, ...] = (0, 1, 2, 3, 4)

    def __post_init__(self):
        if self.history_steps < 1 or self.future_steps < 1:
            raise ValueError("forecast_data: history_steps and future_steps must be >= 1")
        if not 1 <= self.min_history_steps <= self.history_steps:
            raise ValueError("forecast_data: need 1 <= min_history_steps <= history_steps")
        if self.dt <= 0 or self.neighbor_radius <= 0 or self.max_neighbors < 0:
            raise ValueError("forecast_data: dt and neighbor_radius must be > 0, max_neighbors >= 0")
        self.train_offsets_steps = tuple(self.train_offsets_steps)
        offsets = self.train_offsets_steps
        if (not offsets or len(set(offsets)) != len(offsets)
                or not all(isinstance(k, int) and k >= 0 for k in offsets)):
            raise ValueError(f"forecast_data: train_offsets_steps must be distinct integers >= 0, got {offsets!r}")


@dataclass
class ForecastSample:
    """One agent at one frame, everything in its agent frame.

    Attributes:
        frame_id, track_id, agent_type: where the sample came from.
        world_from_agent: [3, 3] agent frame -> world frame.
        history: [H, 3] x, y, heading (rad, agent frame); zeros where invalid.
        history_valid: [H] bool; the last step (the current one) is always True.
        future: [F, 2] x, y; all steps observed.
        neighbors: [N, H, 3] like ``history`` for up to ``max_neighbors`` others.
        neighbors_valid: [N, H] bool.
        ego_map: the frame's map in the ego frame, or None (map source ``none``); one object
            shared by all samples of a frame, so that memory grows with frames, not samples.
        agent_from_ego: [3, 3] ego frame -> agent frame.
        future_timestamps: [F] seconds.
        bev, bev_valid: [T, C] float16 and [T] bool, the mapper's BEV features at T agent-frame
            points (``forecasting/bev_tokens.py``), or None for a forecaster that does not read them.
        map (property): ``ego_map`` in the agent frame, computed on each access.
    """

    frame_id: str
    track_id: str
    agent_type: str
    world_from_agent: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    future: np.ndarray
    neighbors: np.ndarray
    neighbors_valid: np.ndarray
    ego_map: VectorMap | None
    agent_from_ego: np.ndarray
    future_timestamps: np.ndarray
    bev: np.ndarray | None = None
    bev_valid: np.ndarray | None = None

    @property
    def map(self) -> VectorMap | None:
        """The frame's map in the agent frame, or None."""
        return None if self.ego_map is None else transform_map(self.ego_map, self.agent_from_ego)


def states_at(track: AgentTrack, times: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """World x, y, heading of ``track`` at ``times`` [T] -> ([T, 3], valid [T]).

    A time is valid when the track has an observed step within ``tolerance`` seconds.
    """
    states = np.zeros((len(times), 3))
    valid = np.zeros(len(times), dtype=bool)
    if len(track.timestamps) == 0:
        return states, valid
    # np.minimum / np.maximum rather than np.clip: this runs for every agent pair, and clip's
    # checks cost more than the search itself.
    index = np.minimum(np.searchsorted(track.timestamps, times), len(track.timestamps) - 1)
    previous = np.maximum(index - 1, 0)
    closer = np.abs(track.timestamps[previous] - times) < np.abs(track.timestamps[index] - times)
    index = np.where(closer, previous, index)
    valid = (np.abs(track.timestamps[index] - times) <= tolerance) & track.valid[index]
    observed = index[valid]
    states[valid, 0], states[valid, 1], states[valid, 2] = track.x[observed], track.y[observed], track.heading[observed]
    return states, valid


def to_agent_frame(states: np.ndarray, valid: np.ndarray, agent_from_world: np.ndarray) -> np.ndarray:
    """World states [..., 3] (x, y, heading) -> agent-frame states; invalid steps zeroed."""
    out = np.zeros_like(states)
    out[..., :2] = apply(agent_from_world, states[..., :2])
    yaw = np.arctan2(agent_from_world[1, 0], agent_from_world[0, 0])
    out[..., 2] = wrap_angle(states[..., 2] + yaw)
    out[~valid] = 0.0
    return out


def build_sample(track: AgentTrack, others: Sequence[AgentTrack], now: float, frame_id: str,
                 ego_map: VectorMap | None, world_from_ego: np.ndarray,
                 config: ForecastDataConfig, need_future: bool = True) -> ForecastSample | None:
    """The sample of ``track`` at time ``now``, or None when it lacks history or future."""
    tolerance = config.dt / 2
    steps = np.arange(-config.history_steps + 1, config.future_steps + 1)
    times = now + steps * config.dt
    states, valid = states_at(track, times, tolerance)
    h = config.history_steps
    if not valid[h - 1] or valid[:h].sum() < config.min_history_steps:
        return None
    if need_future and not valid[h:].all():
        return None
    x, y, heading = states[h - 1]
    world_from_agent = se2(x, y, heading)
    agent_from_world = invert(world_from_agent)
    local = to_agent_frame(states, valid, agent_from_world)

    neighbor_states, neighbor_valid, distances = [], [], []
    for other in others:
        o_states, o_valid = states_at(other, times[:h], tolerance)
        if not o_valid[-1]:
            continue
        distance = float(np.hypot(o_states[-1, 0] - x, o_states[-1, 1] - y))
        if distance > config.neighbor_radius:
            continue
        neighbor_states.append(to_agent_frame(o_states, o_valid, agent_from_world))
        neighbor_valid.append(o_valid)
        distances.append(distance)
    order = np.argsort(distances, kind="stable")[: config.max_neighbors]
    neighbors = np.array([neighbor_states[i] for i in order]).reshape(len(order), h, 3)
    neighbors_valid = np.array([neighbor_valid[i] for i in order], dtype=bool).reshape(len(order), h)

    return ForecastSample(
        frame_id=frame_id, track_id=track.track_id, agent_type=track.agent_type,
        world_from_agent=world_from_agent, history=local[:h], history_valid=valid[:h].copy(),
        future=local[h:, :2].copy(), neighbors=neighbors, neighbors_valid=neighbors_valid,
        ego_map=ego_map, agent_from_ego=agent_from_world @ world_from_ego, future_timestamps=times[h:].copy(),
    )


def extract_samples(frames: Iterable[Frame], map_source: Callable[[Frame], VectorMap | None],
                    config: ForecastDataConfig | None = None,
                    time_offsets_steps: Sequence[int] = (0,)) -> list[ForecastSample]:
    """All samples of ``frames`` (see the module docstring); ``map_source(frame)`` gives the ego map.

    ``time_offsets_steps``: cut at ``frame.timestamp - k * config.dt`` for each k; the default
    (the frame time only) is what validation and test use. Training passes
    ``config.train_offsets_steps`` (``extract_training_samples``). ``config`` defaults to
    ``ForecastDataConfig()``.
    """
    config = ForecastDataConfig() if config is None else config
    samples = []
    for frame in frames:
        world_from_ego = se2_from_pose(frame.ego_pose)
        ego_from_world = invert(world_from_ego)
        window = frame.gt_map.window
        ego_map, asked = None, False
        for k in time_offsets_steps:
            now = frame.timestamp - k * config.dt
            for track in frame.agents:
                if track.track_id == "ego" or track.agent_type == "ego":
                    continue
                # The window is the ego's at the frame time: the map covers it, whatever the offset.
                current, current_valid = states_at(track, np.array([now]), config.dt / 2)
                if not current_valid[0] or not window.contains(apply(ego_from_world, current[:, :2]))[0]:
                    continue
                if not asked:
                    ego_map, asked = map_source(frame), True  # only for frames with agents in view
                others = [t for t in frame.agents if t is not track]
                sample = build_sample(track, others, now, frame.frame_id, ego_map, world_from_ego, config)
                if sample is not None:
                    samples.append(sample)
    return samples


def extract_training_samples(frames: Iterable[Frame], map_source: Callable[[Frame], VectorMap | None],
                             config: ForecastDataConfig | None = None) -> list[ForecastSample]:
    """The training split's samples: ``extract_samples`` at every ``config.train_offsets_steps``."""
    config = ForecastDataConfig() if config is None else config
    return extract_samples(frames, map_source, config, config.train_offsets_steps)


def with_maps(samples: Sequence[ForecastSample], frames: Iterable[Frame],
              map_source: Callable[[Frame], VectorMap | None]) -> list[ForecastSample]:
    """``samples`` (cut from ``frames``) with their frame's map from ``map_source`` instead.

    Equal to ``extract_samples`` of the same frames with ``map_source``, without cutting the
    tracks again: only the map depends on the source, so the benchmark cuts the test split
    once and swaps maps for each of its twenty map settings.
    """
    by_id = {frame.frame_id: frame for frame in frames}
    ego_maps: dict[str, VectorMap | None] = {}
    out = []
    for sample in samples:
        frame = by_id[sample.frame_id]
        if frame.frame_id not in ego_maps:
            ego_maps[frame.frame_id] = map_source(frame)
        out.append(replace(sample, ego_map=ego_maps[frame.frame_id]))   # agent_from_ego is the frame's already
    return out
