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

Integrity: a split is read only as the bytes its manifest lists. Opening it checks that every
shard is there at the listed size (one ``stat`` each); a shard's sha256 is checked before its
first read. A shard that fails is refused with one line naming it, whether it was cut short,
changed in place, or is a valid shard of another dataset (which would otherwise be read
silently and score as a wrong map). ``split_fingerprint`` hashes a split from those verified
bytes.

Hashes are cached in memory, per process, keyed by the file's path, size, modification and
status-change times and inode, so a reader re-opening shards (the four-shard LRU below cycles
them every training epoch) hashes each one once, at about 1 GB/s. Not in a file beside the
manifest: a reader must not write into a dataset folder (it may be read-only, or shared by
several ``--shard`` processes that would race on one cache file), and a cache kept across
processes would trust a modification time that ``cp -p``, ``rsync -a`` and ``tar`` carry over
from another file; the status-change time, which no tool can set, lives only as long as the
process that saw it.
"""
from __future__ import annotations

import hashlib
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
SHARD_KEYS = frozenset({"file", "frames", "bytes", "sha256"})   # what the manifest lists per shard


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
        self.manifest, self.scenes = split_shards(self.root, split)
        self.split = split
        self.sensors = sensors
        for scene in self.scenes:
            _check_size(self.root, scene)
        self._index = [(s, k) for s, scene in enumerate(self.scenes) for k in range(scene["frames"])]
        self._open: OrderedDict[int, tuple] = OrderedDict()
        self._opened_by = os.getpid()
        window = self.manifest["window"]
        self.window = window

    def __getstate__(self) -> dict:
        # Pickled (a Ray task's copy, vmn/ray_executor.py): without the open shards (open files); the
        # copy opens its own, as a forked one does.
        return {**self.__dict__, "_open": OrderedDict()}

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
        path = verify_shard(self.root, self.scenes[s])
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


def read_manifest(root: str | Path) -> dict:
    """The manifest of the dataset in ``root``, or a ValueError naming what is wrong with it."""
    root = Path(root)
    path = root / "manifest.json"
    if not path.is_file():
        raise ValueError(f"{root}: no manifest.json (not a finished `vmnbench generate` output)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable manifest ({err}); regenerate the dataset "
                         "with `vmnbench generate`") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {manifest.get('format_version')!r}, expected {FORMAT_VERSION}")
    return manifest


def split_shards(root: Path, split: str) -> tuple[dict, list[dict]]:
    """The manifest, and its entries (file, bytes, sha256, ...) of one generated split."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
    manifest = read_manifest(root)
    generated = manifest.get("generated_splits", SPLITS)
    if split not in generated:
        raise ValueError(f"{root}: the {split} split was not generated (this dataset has "
                         f"{', '.join(generated)}); complete it with `vmnbench generate --out {root}` "
                         f"and the config it was made with")
    splits = manifest.get("splits")
    entries = splits.get(split) if isinstance(splits, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and SHARD_KEYS <= e.keys() for e in entries):
        raise ValueError(f"{root / 'manifest.json'}: the {split} split's shards are not listed with "
                         f"{', '.join(sorted(SHARD_KEYS))}; regenerate the dataset with `vmnbench generate`")
    return manifest, entries


#: sha256 of the files this process has hashed, by (path, size, mtime_ns, ctime_ns, inode).
_SHA256: dict[tuple, str] = {}


def shard_sha256(path: str | Path) -> str:
    """The sha256 (hex) of a file's bytes, hashed once per process while the file is unchanged
    (the cache is described in the module docstring)."""
    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino)
    if key not in _SHA256:
        _SHA256[key] = _hash_file(path)
    return _SHA256[key]


def _hash_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_shard(root: Path, entry: dict) -> Path:
    """The path of a manifest entry's shard, if its bytes are the ones the entry lists; else a
    one-line ValueError naming the shard."""
    path = _listed_file(root, entry)
    difference = shard_difference(path, entry)
    if difference is not None:
        _refuse(root, path, difference)
    return path


def shard_difference(path: Path, entry: dict) -> str | None:
    """How the file at ``path`` differs from the shard a manifest entry lists (size, else
    sha256), or None when it is that shard."""
    size = path.stat().st_size
    if size != entry["bytes"]:
        return f"{size} bytes, the manifest lists {entry['bytes']}"
    digest = shard_sha256(path)
    return None if digest == entry["sha256"] else f"sha256 {digest[:16]}, the manifest lists {entry['sha256'][:16]}"


def split_fingerprint(root: str | Path, split: str) -> str:
    """A short hash of one split's shards, from their bytes (each verified against the manifest,
    so a shard changed since is an error, not another fingerprint): equal on two machines exactly
    when they generated the same scenes, whatever other splits each has. 16 hex digits, the
    format benchmark runs have always recorded (``metrics.json`` ``run.test_data``)."""
    root = Path(root)
    _, entries = split_shards(root, split)
    digests = sorted(shard_sha256(verify_shard(root, entry)) for entry in entries)
    return hashlib.sha256(json.dumps(digests).encode("utf-8")).hexdigest()[:16]


def _listed_file(root: Path, entry: dict) -> Path:
    path = root / entry["file"]
    if not path.is_file():
        raise ValueError(f"{path}: shard listed in the manifest is missing")
    return path


def _check_size(root: Path, entry: dict) -> None:
    path = _listed_file(root, entry)
    size = path.stat().st_size
    if size != entry["bytes"]:
        _refuse(root, path, f"{size} bytes, the manifest lists {entry['bytes']}")


def _refuse(root: Path, path: Path, difference: str):
    raise ValueError(f"{path}: damaged shard or not this dataset's ({difference}); rebuild it with "
                     f"`vmnbench generate --out {root} --splits {path.parent.name}` and the config the dataset "
                     "was made with")


def shard_meta(path: Path) -> dict:
    """A shard's ``meta`` member, or a ValueError naming a damaged shard."""
    with _reading(path, opening=True), np.load(path, allow_pickle=False) as shard:
        return meta_of(shard)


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
