"""Sensor-free frames on disk, and finding a dataset's split.

Forecasting needs only a frame's id, time, ego pose, ground-truth map and agent
tracks, so it has its own small file: ``<DIR>/<split>/frames.jsonl``, one frame a
line::

    {"schema_version": 1, "frame_id": "scene-0003/000012", "timestamp": 1.2,
     "ego_pose": [[...4 x 4...]], "gt_map": {...a VectorMap line...},
     "agents": [{"track_id": "ego", "agent_type": "ego", "timestamps": [...],
                 "x": [...], "y": [...], "heading": [...], "speed": [...],
                 "length": 4.5, "width": 1.8, "valid": [true, ...]}, ...]}

A dataset folder without that file is opened with ``vmn.datasets.open_dataset``
(the full sensor dataset from ``vmnbench generate``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from vmn.datasets import open_dataset
from vmn.io import atomic_output, read_json_lines
from vmn.types import AgentTrack, Frame, VectorMap

SCHEMA_VERSION = 1
TRACK_ARRAYS = ("timestamps", "x", "y", "heading", "speed", "valid")


def frame_to_dict(frame: Frame) -> dict:
    agents = []
    for t in frame.agents:
        record = {"track_id": t.track_id, "agent_type": t.agent_type,
                  "length": float(t.length), "width": float(t.width)}
        record.update({name: getattr(t, name).tolist() for name in TRACK_ARRAYS})
        agents.append(record)
    return {"schema_version": SCHEMA_VERSION, "frame_id": frame.frame_id, "timestamp": float(frame.timestamp),
            "ego_pose": np.asarray(frame.ego_pose).tolist(), "gt_map": frame.gt_map.to_dict(), "agents": agents}


def frame_from_dict(data: dict) -> Frame:
    if data.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"schema_version: expected {SCHEMA_VERSION}, got {data.get('schema_version')!r}")
    for key in ("frame_id", "timestamp", "ego_pose", "gt_map", "agents"):
        if key not in data:
            raise ValueError(f"{key}: missing")
    agents = []
    for i, record in enumerate(data["agents"]):
        try:
            agents.append(AgentTrack(**record))
        except (TypeError, ValueError) as err:
            raise ValueError(f"agents[{i}]: {err}") from None
    return Frame(data["frame_id"], float(data["timestamp"]), [], np.zeros((0, 4), np.float32),
                 data["ego_pose"], VectorMap.from_dict(data["gt_map"]), agents)


def write_frames(path: str | os.PathLike, frames: Iterable[Frame]) -> None:
    """Write atomically (temporary file, then rename)."""
    with atomic_output(path) as handle:
        for frame in frames:
            handle.write(json.dumps(frame_to_dict(frame), allow_nan=False) + "\n")


def read_frames(path: str | os.PathLike) -> list[Frame]:
    return read_json_lines(path, frame_from_dict)


def load_split(data_dir: str | os.PathLike, split: str) -> list[Frame]:
    """The frames of ``split`` in ``data_dir`` (see the module docstring)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"{data_dir}: no such dataset folder")
    path = data_dir / split / "frames.jsonl"
    if path.is_file():
        return read_frames(path)
    return list(open_dataset(data_dir, split=split, sensors=False))
