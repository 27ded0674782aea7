"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors and plain values only: ``format``, ``version``,
``config`` ({"map_model": ..., "map_train": ...}), ``model`` (state dict) and, for a
training checkpoint, ``optimizer``, ``epoch``, ``step``, ``rng`` and ``history``.
A JSON card with the config and metrics is written beside it.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from vmn.model.config import model_config
from vmn.model.vectormapnet import VectorMapNet

FORMAT = "vectormapnet"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or does not match its model."""


def save_checkpoint(path: str | os.PathLike, state: dict, card: dict | None = None) -> None:
    """torch.save to a temporary file in the same folder, then rename: never a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save({"format": FORMAT, "version": VERSION, **state}, tmp)
    os.replace(tmp, path)
    if card is not None:
        card_path = path.with_suffix(".json")
        tmp_card = card_path.with_name(f".{card_path.name}.{os.getpid()}.tmp")
        tmp_card.write_text(json.dumps(card, indent=2, default=str) + "\n", encoding="utf-8")
        os.replace(tmp_card, card_path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file; all mean the same to a user
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt, truncated, or not a tensors-only "
                              f"file written by vmnbench train-map; torch.load raised {type(err).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a VectorMapNet checkpoint (no format={FORMAT!r} entry)")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {state.get('version')!r}, this code reads {VERSION}")
    for key in ("config", "model"):
        if key not in state:
            raise CheckpointError(f"{path}: checkpoint has no {key!r} entry")
    return state


def model_from_state(state: dict, where: str = "checkpoint") -> VectorMapNet:
    config = model_config(state["config"].get("map_model"))
    model = VectorMapNet(config)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        detail = str(err).splitlines()
        raise CheckpointError(f"{where}: weights do not match the model config stored with them "
                              f"({' '.join(line.strip() for line in detail[:2])})") from None
    return model


def load_model(path: str | os.PathLike) -> VectorMapNet:
    """A trained VectorMapNet in eval mode; ``model.predict(frame) -> VectorMap``."""
    model = model_from_state(load_checkpoint(path), str(path))
    return model.eval()
