"""Small hand-built frames for the forecasting tests."""
from __future__ import annotations

import numpy as np

from vmn.types import DEFAULT_WINDOW, AgentTrack, Frame, MapElement, VectorMap


def straight_track(track_id, x0, y0, heading, speed, times, agent_type="car", valid=None):
    """A track driving straight at constant speed from (x0, y0) at time 0 (world frame)."""
    times = np.asarray(times, dtype=np.float64)
    x = x0 + speed * np.cos(heading) * times
    y = y0 + speed * np.sin(heading) * times
    valid = np.ones(len(times), bool) if valid is None else np.asarray(valid)
    return AgentTrack(track_id, agent_type, times, x, y, np.full(len(times), heading), np.full(len(times), speed),
                      4.5, 1.8, valid)


def frame_with(agents, now=1.0, ego_xy=(0.0, 0.0), ego_yaw=0.0, elements=None, frame_id="scene-0000/000001"):
    pose = np.eye(4)
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = ego_xy
    if elements is None:
        elements = [MapElement("divider", [[-30.0, 1.75], [30.0, 1.75]]),
                    MapElement("boundary", [[-30.0, -5.0], [0.0, -5.0], [30.0, -6.0]]),
                    MapElement("ped_crossing", [[10.0, -3.0], [14.0, -3.0], [14.0, 3.0], [10.0, 3.0], [10.0, -3.0]])]
    return Frame(frame_id, now, [], np.zeros((0, 4), np.float32), pose,
                 VectorMap(frame_id, elements, DEFAULT_WINDOW), agents)


def times(start=0.0, end=4.0, dt=0.1):
    return np.round(np.arange(start, end + 1e-9, dt), 6)
