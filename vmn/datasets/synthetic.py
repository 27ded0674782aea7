"""Reader of the synthetic datasets that ``vmnbench generate`` writes (``sim/dataset.py``).

On-disk format (``FORMAT_VERSION`` 1)::

    DIR/manifest.json            resolved config, seed, package version, splits, counts, sha256 per shard
                                 (and ``generated_splits`` when some split was not generated)
    DIR/<split>/scene-0007.npz   one shard per scene (train / val / test; a scene is in one split only)

A shard is a zip of ``.npy`` members (written with fixed timestamps, so equal
inputs give equal bytes); ``np.load`` reads each member only when asked, so a
frame loads without its neighbours' sensors:

- ``meta``: UTF-8 JSON (uint8 array): scene id, layout, seeds, camera names,
  keyframe steps, frame ids, track ids / types, and the ground-truth maps
  (``VectorMap.to_dict()`` per keyframe, ego frame, clipped to the window);
- ``timestamps`` [K] s, ``ego_pose`` [K, 4, 4] world <- ego, ``intrinsics``
  [C, 3, 3], ``extrinsics`` [C, 4, 4] ego <- camera (camera x right, y down, z forward);
- ``images_<k>`` [C, H, W, 3] uint8 for keyframe k (absent when cameras are off);
- ``lidar_xyz_<k>`` [N, 3] int16 centimetres and ``lidar_i_<k>`` [N] uint8
  intensity x 255, ego frame (decoded to float32 [N, 4]: 1 cm / 1/255 steps);
- ``tracks_t`` [T] s and ``tracks_{x,y,heading,speed}`` [A, T] float64 and
  ``tracks_valid`` [A, T] bool at 10 Hz, world frame; ``tracks_{length,width,height}``
  [A]; ``tracks_crashed`` [A] bool (valid is False from a crash on);
- ``map_*``: the scene's static map in the world frame (sim.static_map.StaticMap:
  centre lines, dividers, edge lines, crossings, drivable surfaces, boundaries,
  paint quads, clutter), so that the road network's extras are saved with it.
"""
from __future__ import annotations

import json
import os
import zipfile
import zlib
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import numpy as np

from vmn.types import AgentTrack, Camera, Frame, VectorMap

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
LIDAR_SCALE = 100.0   # int16 centimetres
INTENSITY_SCALE = 255.0
OPEN_SHARDS = 4        # shards kept open by a reader


def meta_of(shard) -> dict:
    return json.loads(bytes(shard["meta"]).decode("utf-8"))


class SyntheticDataset(Sequence):
    """The keyframes of one split, in scene order; ``dataset[i]`` is a ``Frame``.

    With ``sensors=False`` frames come with ``cameras=[]`` and an empty LiDAR
    array, and only ``meta`` and the track arrays are read (fast scans for
    forecasting).
    """

    def __init__(self, root: str | Path, split: str = "test", sensors: bool = True):
        self.root = Path(root)
        if split not in SPLITS:
            raise ValueError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
        manifest_path = self.root / "manifest.json"
        if not manifest_path.is_file():
            raise ValueError(f"{self.root}: no manifest.json (not a finished `vmnbench generate` output)")
        try:
            self.manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{manifest_path}: not a readable manifest ({err}); regenerate the dataset "
                             "with `vmnbench generate`") from None
        if not isinstance(self.manifest, dict):
            raise ValueError(f"{manifest_path}: expected a JSON object, got {type(self.manifest).__name__}")
        if self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{manifest_path}: format_version {self.manifest.get('format_version')!r}, "
                             f"expected {FORMAT_VERSION}")
        generated = self.manifest.get("generated_splits", SPLITS)
        if split not in generated:
            raise ValueError(f"{self.root}: the {split} split was not generated (this dataset has "
                             f"{', '.join(generated)}); complete it with `vmnbench generate --out {self.root}` "
                             f"and the config it was made with")
        self.split = split
        self.sensors = sensors
        self.scenes = self.manifest["splits"][split]
        self._index = [(s, k) for s, scene in enumerate(self.scenes) for k in range(scene["frames"])]
        self._open: OrderedDict[int, tuple] = OrderedDict()
        self._opened_by = os.getpid()
        window = self.manifest["window"]
        self.window = window

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        scene, k = self._index[i]
        return self._frame(scene, k)

    @property
    def frame_ids(self) -> list[str]:
        ids = []
        for s, scene in enumerate(self.scenes):
            ids += self._shard(s)[1]["frame_ids"]
        return ids

    def scene_tracks(self, scene_index: int) -> list[AgentTrack]:
        """All tracks of one scene over its whole recording (10 Hz, world frame)."""
        shard, meta, tracks = self._shard(scene_index)
        return _tracks(meta, tracks, 0, len(tracks["tracks_t"]))

    def _shard(self, s: int):
        if self._opened_by != os.getpid():
            # A forked worker (vmn.parallel): the shards its parent opened share their file offsets
            # with the parent's, so reading them here would garble both; it opens its own.
            self._open, self._opened_by = OrderedDict(), os.getpid()
        if s in self._open:
            self._open.move_to_end(s)
            return self._open[s]
        path = self.root / self.scenes[s]["file"]
        if not path.is_file():
            raise ValueError(f"{path}: shard listed in the manifest is missing")
        with _reading(path, opening=True):
            shard = np.load(path, allow_pickle=False)
            meta = meta_of(shard)
            tracks = {name: shard[name] for name in shard.files if name.startswith("tracks_")}
            tracks["timestamps"], tracks["ego_pose"] = shard["timestamps"], shard["ego_pose"]
        self._open[s] = (shard, meta, tracks)
        if len(self._open) > OPEN_SHARDS:
            _, (old, _, _) = self._open.popitem(last=False)
            old.close()
        return self._open[s]

    def _frame(self, s: int, k: int) -> Frame:
        shard, meta, tracks = self._shard(s)
        with _reading(self.root / self.scenes[s]["file"]):
            return self._read_frame(shard, meta, tracks, k)

    def _read_frame(self, shard, meta: dict, tracks: dict, k: int) -> Frame:
        step = meta["keyframe_steps"][k]
        past, future = meta["track_past_steps"], meta["track_future_steps"]
        agents = _tracks(meta, tracks, max(step - past, 0), min(step + future + 1, len(tracks["tracks_t"])))
        cameras, lidar = [], np.zeros((0, 4), dtype=np.float32)
        if self.sensors:
            if f"images_{k:03d}" in shard.files:
                images = shard[f"images_{k:03d}"]
                intrinsics, extrinsics = shard["intrinsics"], shard["extrinsics"]
                cameras = [Camera(name, images[c], intrinsics[c], extrinsics[c])
                           for c, name in enumerate(meta["camera_names"])]
            if f"lidar_xyz_{k:03d}" in shard.files:
                xyz = shard[f"lidar_xyz_{k:03d}"].astype(np.float32) / LIDAR_SCALE
                intensity = shard[f"lidar_i_{k:03d}"].astype(np.float32) / INTENSITY_SCALE
                lidar = np.concatenate([xyz, intensity[:, None]], axis=1)
        return Frame(meta["frame_ids"][k], float(tracks["timestamps"][k]), cameras, lidar,
                     tracks["ego_pose"][k], VectorMap.from_dict(meta["gt_maps"][k]), agents)


#: What reading a damaged shard (cut short, overwritten) raises: from its zip members' data
#: anywhere, and on opening also a missing member (KeyError) or a file that is no zip (ValueError).
DAMAGED_MEMBER = (zipfile.BadZipFile, zlib.error, EOFError)
DAMAGED_ON_OPENING = DAMAGED_MEMBER + (KeyError, ValueError)


@contextmanager
def _reading(path: Path, opening: bool = False):
    """Turn the errors of a damaged shard file into one that names it."""
    try:
        yield
    except DAMAGED_ON_OPENING if opening else DAMAGED_MEMBER as err:
        raise ValueError(f"{path}: damaged shard ({type(err).__name__}: {err}); regenerate the dataset "
                         "with `vmnbench generate`") from err


def _tracks(meta: dict, tracks: dict, start: int, stop: int) -> list[AgentTrack]:
    valid = tracks["tracks_valid"][:, start:stop]
    out = []
    for a in np.flatnonzero(valid.any(axis=1)):
        out.append(AgentTrack(meta["track_ids"][a], meta["agent_types"][a], tracks["tracks_t"][start:stop],
                              tracks["tracks_x"][a, start:stop], tracks["tracks_y"][a, start:stop],
                              tracks["tracks_heading"][a, start:stop], tracks["tracks_speed"][a, start:stop],
                              float(tracks["tracks_length"][a]), float(tracks["tracks_width"][a]), valid[a]))
    return out
