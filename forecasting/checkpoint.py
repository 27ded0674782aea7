"""Forecaster checkpoints: atomic writes, safe loads (``torch.load(weights_only=True)``).

Two files per run:

- ``model.pt`` (the best epoch by validation minFDE; what ``load_model`` reads):
  ``{"format": FORMAT, "version": VERSION, "meta": {...}, "model": state_dict}``
- ``checkpoint.pt`` (the last epoch; what ``--resume`` reads): the same plus
  ``optimizer``, ``scheduler``, ``epoch``, ``best_minFDE``, ``torch_rng``.

``meta`` holds what rebuilds the model: ``model_config`` and ``data_config``
(dicts of the dataclasses), ``use_map``, ``map_source``, ``history_steps``,
``future_steps``. Only tensors and plain Python values are stored, so the safe
loader reads everything.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

FORMAT = "vmnbench-forecast"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt or of another format."""


def save(path: str | os.PathLike, payload: dict) -> None:
    """Write then rename, so a crash never leaves a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False)
    handle.close()
    try:
        torch.save({"format": FORMAT, "version": VERSION, **payload}, handle.name)
        os.replace(handle.name, path)
    except BaseException:
        os.unlink(handle.name)
        raise


def load(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file; all mean the same here
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a forecaster checkpoint (format {FORMAT!r} expected)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r}, expected {VERSION}")
    for key in ("meta", "model"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return payload
