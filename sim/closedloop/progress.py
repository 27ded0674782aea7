"""Closed-loop episodes on disk as they finish, so that an interrupted run drives only the rest.

A progress file is JSON Lines: a header ``{"key": KEY}`` naming what decides the episodes'
results (config, models, seeds), then one line per finished episode, flushed as it ends. A
rerun under the same key keeps those episodes; under another key it starts afresh. A last line
cut short by the interruption is dropped.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from vmn.io import atomic_output


def finished_episodes(path: Path, key: str, log: Callable[[str], None] = print) -> list[dict]:
    """The episode records of a progress file written under ``key``, in the order written; none
    when the file is missing or was written for another key."""
    if not path.is_file():
        return []
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0]) if lines else {}
    except json.JSONDecodeError:
        return []
    if header.get("key") != key:
        log(f"{path}: written by a run with another config, map source, model or seed; starting afresh")
        return []
    done = []
    for line in lines[1:]:
        try:
            done.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return done


class EpisodeLog:
    """Appends episode records to a progress file under ``key``; opened with the records kept."""

    def __init__(self, path: Path, key: str, kept: list[dict]):
        with atomic_output(path) as handle:   # the records kept, before anything is driven
            handle.write(json.dumps({"key": key}) + "\n")
            handle.writelines(json.dumps(record) + "\n" for record in kept)
        self.path = path
        self.handle = open(path, "a")

    def append(self, record: dict) -> None:
        self.handle.write(json.dumps(record) + "\n")
        self.handle.flush()   # each episode on disk as soon as it ends: an interruption loses none

    def close(self) -> None:
        self.handle.close()

    def __enter__(self) -> EpisodeLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
