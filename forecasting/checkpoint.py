"""Forecaster checkpoints: atomic writes, safe loads (``torch.load(weights_only=True)``).

Two files per run:

- ``model.pt`` (the last epoch's model, or the best by validation minFDE with
  ``keep = "best_val"``; what ``load_model`` reads):
  ``{"format": FORMAT, "version": VERSION, "meta": {...}, "model": state_dict}``
- ``checkpoint.pt`` (the last epoch; what ``--resume`` reads): the same plus
  ``optimizer``, ``scheduler``, ``epoch``, ``best``, ``last``, ``torch_rng``,
  ``train_config``.

``meta`` holds what rebuilds the model: ``model_config`` and ``data_config``
(dicts of the dataclasses), ``use_map``, ``use_bev`` (absent before the BEV attention: False),
``map_source``, ``history_steps``, ``future_steps``; ``bev_weights``, the fingerprint of the
BEV extractor whose features a BEV-reading model learnt on (else None); and ``init_from``, the
file hash (``vmn.io.file_hash``) of the model a warm-started run began from, or None. Only
tensors and plain Python values are stored, so the safe loader reads everything.
"""
from __future__ import annotations

import os

from vmn.io import check_finite_weights, load_torch, save_torch

FORMAT = "vmnbench-forecast"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt or of another format."""


def save(path: str | os.PathLike, payload: dict) -> None:
    """Write then rename, so a crash never leaves a half-written checkpoint."""
    save_torch(path, {"format": FORMAT, "version": VERSION, **payload})


def load(path: str | os.PathLike) -> dict:
    """A checkpoint's dict; every reader (``load_model``, ``--resume``, ``--init-from``) gets finite weights."""
    payload = load_torch(path, FORMAT, VERSION, ("meta", "model"), "forecaster", CheckpointError)
    check_finite_weights(path, payload["model"], CheckpointError)
    return payload
