"""Dataset readers: ``open_dataset(root, split, kind)`` returns a sequence of ``vmn.types.Frame``.

- ``kind="synthetic"`` reads what ``vmnbench generate`` writes (format in
  ``vmn/datasets/synthetic.py``), lazily one frame at a time;
- ``kind="av2"`` takes an Argoverse 2 sensor-log folder: one frame per LiDAR
  sweep (``vmn/datasets/av2.py``; ``split`` is not used, a log is one split);
- ``kind="nuscenes"`` takes a nuScenes root: the keyframes of the scenes of
  ``split`` (the devkit's split names, or ``all``), through nuscenes-devkit
  (``vmn/datasets/nuscenes.py``).
The real-data adapters import their dependencies only when asked for.
"""
from __future__ import annotations

from pathlib import Path

from vmn.datasets.synthetic import SyntheticDataset

KINDS = ("synthetic", "av2", "nuscenes")


def open_dataset(root: str | Path, split: str = "test", kind: str = "synthetic", sensors: bool = True):
    """The frames of ``split`` under ``root``.

    ``sensors=False`` skips images and LiDAR (``cameras=[]``, empty ``lidar``):
    a fast scan of poses, ground-truth maps and agent tracks.
    """
    if kind == "synthetic":
        return SyntheticDataset(root, split, sensors=sensors)
    if kind == "av2":
        from vmn.datasets.av2 import log_frames

        frames = log_frames(root)
        return frames if sensors else [_without_sensors(f) for f in frames]
    if kind == "nuscenes":
        from vmn.datasets.nuscenes import split_frames

        return split_frames(root, split, sensors=sensors)
    raise ValueError(f"kind: unknown dataset kind {kind!r}; expected one of {', '.join(KINDS)}")


def _without_sensors(frame):
    import numpy as np

    from vmn.types import Frame

    return Frame(frame.frame_id, frame.timestamp, [], np.zeros((0, 4), np.float32), frame.ego_pose, frame.gt_map,
                 frame.agents)


__all__ = ["open_dataset", "SyntheticDataset", "KINDS"]
