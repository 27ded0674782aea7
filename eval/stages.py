"""Stages of a benchmark run that are skipped when their inputs have not changed.

A stage is named, keyed by a JSON-able description of everything it depends on
(config tables, seeds, the hashes of upstream outputs), and produces files. Its
stamp (``<run>/stages/<name>.json``) records the key's hash and the time it took;
a later run with the same key and all outputs present skips it. An interrupted
stage leaves no stamp, so it runs again.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Callable

from vmn.io import write_json

WORK_KEY_FILE = ".stage-key"   # in a stage's work_dir: the key its files were written for


def key_hash(key) -> str:
    """A short, stable hash of a JSON-able key."""
    text = json.dumps(key, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


class Stages:
    def __init__(self, run_dir: str | Path, force: bool = False, log: Callable[[str], None] = print):
        self.stamp_dir = Path(run_dir) / "stages"
        self.force = force
        self.log = log
        self.timings: dict[str, float] = {}
        self.skipped: list[str] = []

    def run(self, name: str, key, outputs: list[Path], work: Callable[[], None],
            work_dir: Path | None = None) -> bool:
        """Run ``work`` unless a stamp with the same key exists and every output does.

        ``work_dir`` is a folder the work resumes from (a training run's checkpoints): it is
        kept only for a rerun of the same key, e.g. after an interruption, and emptied when the
        key changed or ``force`` is set, so a stage never resumes work done for other inputs.
        Returns True when the stage ran, False when it was skipped.
        """
        digest = key_hash(key)
        stamp = self.stamp_dir / f"{name}.json"
        recorded = self._stamp_if_done(name, key, outputs)
        if recorded is not None:
            self.log(f"[{name}] inputs unchanged: skipped (took {recorded['seconds']:.1f} s when it ran)")
            self.skipped.append(name)
            self.timings[name] = 0.0
            return False
        self.log(f"[{name}] running")
        stamp.unlink(missing_ok=True)   # an interrupted rerun (e.g. under --retrain) must not pass for done
        if work_dir is not None:
            self._prepare(Path(work_dir), digest)
        start = time.perf_counter()
        work()
        seconds = time.perf_counter() - start
        missing = [str(p) for p in outputs if not Path(p).exists()]
        if missing:
            raise RuntimeError(f"stage {name} finished without writing {missing[0]}")
        write_json(stamp, {"key_hash": digest, "key": key, "seconds": seconds})
        self.timings[name] = seconds
        self.log(f"[{name}] done in {seconds:.1f} s")
        return True

    def done(self, name: str, key, outputs: list[Path]) -> bool:
        """Whether ``run`` would skip this stage: a stamp with the same key, every output there."""
        return self._stamp_if_done(name, key, outputs) is not None

    def _stamp_if_done(self, name: str, key, outputs: list[Path]) -> dict | None:
        """The stage's stamp when ``run`` would skip it, else None."""
        stamp = self.stamp_dir / f"{name}.json"
        if self.force or not stamp.is_file() or not all(Path(p).exists() for p in outputs):
            return None
        recorded = json.loads(stamp.read_text())
        return recorded if recorded.get("key_hash") == key_hash(key) else None

    def _prepare(self, work_dir: Path, digest: str) -> None:
        marker = work_dir / WORK_KEY_FILE
        if work_dir.exists() and (self.force or not marker.is_file() or marker.read_text().strip() != digest):
            self.log(f"[{work_dir.name}] inputs changed since its files were written: starting afresh")
            shutil.rmtree(work_dir)
        work_dir.mkdir(parents=True, exist_ok=True)
        marker.write_text(digest + "\n")
