"""The map model's BEV features on disk: what ``predict-map --bev-out DIR`` writes and what
training the generator alone (``map_train.generator_epochs``) reads.

One pair of files per shard of the split (``vmn/shards.py``; no suffix without a shard):

- ``bev[.shard-i-of-N].npy``: float16 [F, C, H, W], the level-0 BEV feature map of each of the
  shard's F frames in eval mode: the tensor the detector's first level and the generator read
  (rows follow y, columns follow x; C = ``map_model.d_model``, H x W = grid / bev_downsample).
  The CPU preset's 128 x 25 x 50 is 320 KB a frame.
- ``bev[...].json``: its card: ``frame_ids`` (row order), ``shape``, ``dtype``, ``window`` (the
  ego-frame area the grid covers, metres: xmin, xmax, ymin, ymax), the checkpoint's SHA-256 and
  ``bev_weights``, a fingerprint of the BEV extractor's weights. Features are valid only for a
  model with the same extractor, and readers check that fingerprint. A card without ``window``
  covers the default window, as every model did before the field.

Both are written atomically; a folder may hold every shard of one split. ``export_features``
writes a whole split's features with no decoding (what stage 3 does when it is given none).
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from vmn.io import atomic_output
from vmn.model.vectormapnet import VectorMapNet
from vmn.types import DEFAULT_WINDOW, Window

DTYPE = np.float16
STEM = "bev"


class BevFeatureError(ValueError):
    """Feature files that are missing, damaged, or from another model."""


def bev_weights_fingerprint(model: VectorMapNet) -> str:
    """SHA-256 of the BEV extractor's parameters and buffers (names, shapes, bytes)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.bev.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


class BevFeatureWriter:
    """Streams one shard's features into ``DIR/bev[suffix].npy``; ``close()`` publishes the pair."""

    def __init__(self, out_dir: str | os.PathLike, model: VectorMapNet, num_frames: int, suffix: str = "",
                 checkpoint_sha256: str | None = None):
        nx, ny = model.config.grid
        down = model.config.bev_downsample
        self.shape = (model.config.d_model, ny // down, nx // down)            # [C, H, W]
        self.path = Path(out_dir) / f"{STEM}{suffix}.npy"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.array = np.lib.format.open_memmap(self.partial, mode="w+", dtype=DTYPE,
                                               shape=(num_frames, *self.shape))  # [F, C, H, W]
        self.frame_ids: list[str] = []
        window = Window(*model.config.window)
        self.card = {"shape": list(self.shape), "dtype": np.dtype(DTYPE).name,
                     "window": [window.xmin, window.xmax, window.ymin, window.ymax],
                     "checkpoint_sha256": checkpoint_sha256, "bev_weights": bev_weights_fingerprint(model)}

    def add(self, frame_ids: list[str], features: np.ndarray) -> None:
        """features [B, C, H, W] of the next B frames, in order."""
        start = len(self.frame_ids)
        if features.shape[1:] != self.shape or start + len(frame_ids) > len(self.array):
            raise ValueError(f"BEV features {features.shape} do not fit {self.path} "
                             f"([{len(self.array)}, {', '.join(map(str, self.shape))}], {start} written)")
        self.array[start: start + len(frame_ids)] = features
        self.frame_ids += frame_ids

    def close(self) -> Path:
        if len(self.frame_ids) != len(self.array):
            raise ValueError(f"{self.path}: {len(self.frame_ids)} of {len(self.array)} frames written")
        self.array.flush()
        del self.array
        os.replace(self.partial, self.path)
        with atomic_output(self.path.with_suffix(".json")) as handle:
            handle.write(json.dumps({**self.card, "frame_ids": self.frame_ids}, indent=1) + "\n")
        return self.path


def position_key(index: int, frame_id: str) -> str:
    """The key ``export_features`` files frame ``index`` of a training set under: its position
    first, since datasets joined with ``--extra-data`` repeat each other's frame ids."""
    return f"{index:06d} {frame_id}"


def export_features(model: VectorMapNet, frames, out_dir: str | os.PathLike, batch_size: int = 4,
                    progress: bool = False) -> "BevFeatures":
    """Write every frame's eval-mode level-0 features into ``out_dir`` (one unsharded pair, each
    frame under its ``position_key``) and return them. Features already there from this very BEV
    extractor for these very frames, in this order, are reused, not rewritten. Leaves the model
    in eval mode."""
    out_dir = Path(out_dir)
    if (out_dir / f"{STEM}.json").is_file():
        try:
            existing = BevFeatures(out_dir)
        except BevFeatureError:
            existing = None
        keys = [position_key(i, frames[i].frame_id) for i in range(len(frames))]
        if existing is not None and existing.fingerprint == bev_weights_fingerprint(model) \
                and len(existing.rows) == len(keys) and all(key in existing for key in keys):
            return existing
    model.eval()
    writer = BevFeatureWriter(out_dir, model, len(frames))
    for start in tqdm(range(0, len(frames), batch_size), desc="BEV features", disable=not progress, leave=False):
        indices = range(start, min(start + batch_size, len(frames)))
        batch = [frames[i] for i in indices]
        with torch.no_grad():
            levels = model.bev(model.encoder(batch).to(model.device))
        writer.add([position_key(i, frame.frame_id) for i, frame in zip(indices, batch)],
                   levels[0].cpu().numpy().astype(DTYPE))                                    # [B, C, H, W]
    writer.close()
    return BevFeatures(out_dir)


class BevFeatures:
    """Every shard's features in one or more folders (e.g. one per split), memory-mapped;
    ``features(frame_ids)`` -> float32 tensor. All must come from one BEV extractor and cover one
    window, ``window``."""

    def __init__(self, *folders: str | os.PathLike):
        if not folders:
            raise BevFeatureError("BEV features: no folder given")
        cards = []
        for folder in map(Path, folders):
            found = sorted(folder.glob(f"{STEM}*.json"))
            if not found:
                raise BevFeatureError(f"{folder}: no BEV feature files (write them with `vmnbench predict-map "
                                      f"--bev-out {folder}`)")
            cards += found
        self.folder = " ".join(str(folder) for folder in folders)
        self.arrays, self.rows, self.fingerprints, windows, shapes = [], {}, set(), set(), set()
        default_window = [DEFAULT_WINDOW.xmin, DEFAULT_WINDOW.xmax, DEFAULT_WINDOW.ymin, DEFAULT_WINDOW.ymax]
        for card_path in cards:
            try:
                card = json.loads(card_path.read_text())
                array = np.load(card_path.with_suffix(".npy"), mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as err:
                raise BevFeatureError(f"{card_path.with_suffix('.npy')}: unreadable BEV features ({err})") from None
            expected = (len(card.get("frame_ids", [])), *card.get("shape", []))
            if array.dtype != DTYPE or array.shape != expected:
                raise BevFeatureError(f"{card_path.with_suffix('.npy')}: holds {array.dtype} {list(array.shape)}, "
                                      f"its card says {np.dtype(DTYPE).name} {list(expected)}")
            if not isinstance(card.get("bev_weights"), str):
                raise BevFeatureError(f"{card_path}: the card has no bev_weights fingerprint (damaged card)")
            self.fingerprints.add(card["bev_weights"])
            windows.add(tuple(card.get("window", default_window)))
            shapes.add(array.shape[1:])
            for row, frame_id in enumerate(card["frame_ids"]):
                if frame_id in self.rows:
                    raise BevFeatureError(f"{card_path}: frame {frame_id} has features in another file too")
                self.rows[frame_id] = (len(self.arrays), row)
            self.arrays.append(array)
        if len(self.fingerprints) != 1 or len(windows) != 1 or len(shapes) != 1:
            raise BevFeatureError(f"{self.folder}: its feature files come from {len(self.fingerprints)} different "
                                  f"BEV extractors, {len(windows)} windows and {len(shapes)} shapes; give one "
                                  f"model's features")
        self.fingerprint = next(iter(self.fingerprints))
        self.window = Window(*next(iter(windows)))
        self.shape = next(iter(shapes))   # (C, H, W)

    def check_model(self, model: VectorMapNet) -> None:
        """Refuse features that another BEV extractor computed."""
        if bev_weights_fingerprint(model) not in self.fingerprints:
            raise BevFeatureError(f"{self.folder}: these BEV features come from another model's BEV extractor; "
                                  f"write them again with this checkpoint (`vmnbench predict-map --bev-out`)")

    def __contains__(self, frame_id: str) -> bool:
        return frame_id in self.rows

    def features(self, frame_ids: list[str]) -> torch.Tensor:
        """[B, C, H, W] float32 for these frames; a missing frame or a non-finite value is refused."""
        missing = [f for f in frame_ids if f not in self.rows]
        if missing:
            raise BevFeatureError(f"{self.folder}: no BEV features for frame {missing[0]}")
        stacked = np.stack([self.arrays[file][row] for file, row in (self.rows[f] for f in frame_ids)])
        if not np.isfinite(stacked).all():
            raise BevFeatureError(f"{self.folder}: BEV features of {frame_ids} are not finite (damaged file)")
        return torch.from_numpy(stacked.astype(np.float32))
