"""A `vmnbench run` killed (SIGKILL, workers and all) in each of its stages and run again until it
finishes writes the metrics.json of a run never interrupted (issue 31, part 7)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "configs" / "quick.toml"

# Where a run is killed: the first output line that holds the text, then the wait in seconds
# before the kill (into the stage's work). The trained stages log "[stage] running"; the sweep
# logs each point and the closed loop shows a progress bar. A kill that lands after its stage
# has ended falls in a later stage; a stage that finished that way is skipped by the rerun and
# has no kill of its own.
KILL_POINTS = [("[generate] running", 2.0), ("[train-map] running", 1.0), ("[predict-map] running", 0.0),
               ("[train-forecast-none] running", 0.0), ("[train-forecast-gt] running", 0.0),
               ("[train-forecast-pred] running", 0.0), ("[sensitivity]", 0.0), ("closed loop:", 1.0)]


def _command(root: Path) -> list[str]:
    return [sys.executable, "-m", "eval.cli", "run", "--config", str(QUICK), "--out", str(root / "run"),
            "--set", f"benchmark.data_root='{root / 'data'}'", "--set", f"benchmark.checkpoints='{root}/none'",
            "--set", "benchmark.workers=2"]


def _run(root: Path, kill_points: list[tuple[str, float]]) -> tuple[tuple[str, float] | None, str]:
    """One `vmnbench run` in its own process group, killed with its workers at the first of
    ``kill_points`` its output reaches. The points of stages the run skips (finished before) are
    removed from ``kill_points``. Returns the point killed at (None: the run finished) and the output."""
    process = subprocess.Popen(_command(root), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    output = []
    for line in process.stdout:
        output.append(line)
        if "inputs unchanged: skipped" in line:
            stage = line.split("]")[0] + "]"
            kill_points[:] = [point for point in kill_points if not point[0].startswith(stage)]
        reached = next((point for point in kill_points if point[0] in line), None)
        if reached is not None:
            time.sleep(reached[1])
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return reached, "".join(output)
    assert process.wait() == 0, "".join(output[-20:])
    return None, "".join(output)


def _metrics(root: Path) -> dict:
    """metrics.json less what differs between any two runs (timings, the data folder's path)."""
    metrics = json.loads((root / "run" / "metrics.json").read_text())
    metrics.pop("timings")
    (data,) = (root / "data").iterdir()
    assert metrics["run"].pop("data") == str(data)
    return metrics


@pytest.mark.slow
def test_a_run_killed_in_every_stage_and_rerun_writes_the_uninterrupted_metrics(tmp_path):
    interrupted, remaining, kills = tmp_path / "interrupted", list(KILL_POINTS), 0
    while remaining:
        killed_at, output = _run(interrupted, remaining)
        if killed_at is None:
            assert not remaining, f"the run finished before {remaining[0][0]!r}:\n{output[-2000:]}"
            break
        remaining.remove(killed_at)
        kills += 1
        assert not (interrupted / "run" / "metrics.json").exists()
    assert kills >= len(KILL_POINTS) // 2, f"only {kills} kills landed"
    killed_at, output = _run(interrupted, [])
    assert "inputs unchanged: skipped" in output   # the rerun kept the stages that had finished
    _run(tmp_path / "uninterrupted", [])
    assert _metrics(interrupted) == _metrics(tmp_path / "uninterrupted")
