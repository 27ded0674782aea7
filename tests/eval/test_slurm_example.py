"""docs/slurm-array.sh: a Slurm job array's tasks run `--shard i/N` of a stage, and together write
what one command writes."""
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "docs" / "slurm-array.sh"
#: Two scenes, short ones: a job array of two tasks, one scene each.
TINY = ["--set", "data.train_scenes=1", "--set", "data.val_scenes=0", "--set", "data.test_scenes=1",
        "--set", "data.warmup_s=0.5", "--set", "data.duration_s=4.0"]


def _task(index: int, count: int, *args: str, program: str | None = None, **env) -> subprocess.CompletedProcess:
    """Array task ``index`` of ``count`` (the variables Slurm sets), running the script on ``args``."""
    program = program or f"{shlex.quote(sys.executable)} -m eval.cli"
    environ = {**os.environ, "SLURM_ARRAY_TASK_ID": str(index), "SLURM_ARRAY_TASK_COUNT": str(count),
               "SLURM_CPUS_PER_TASK": "1", "VMNBENCH": program, **env,
               "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=300, env=environ,
                          cwd=ROOT)


@pytest.mark.slow
def test_the_array_tasks_together_generate_the_dataset_of_one_command(tmp_path):
    from sim.dataset import generate_dataset, quick_config

    out = tmp_path / "array"
    first = _task(0, 2, "generate", "--config", "quick", "--out", str(out), *TINY)
    assert first.returncode == 0, first.stderr
    assert "no manifest yet" in first.stdout and not (out / "manifest.json").exists()
    second = _task(1, 2, "generate", "--config", "quick", "--out", str(out), *TINY)
    assert second.returncode == 0, second.stderr
    quick = quick_config()
    generate_dataset({**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 1,
                                        "warmup_s": 0.5, "duration_s": 4.0}}, tmp_path / "one", seed=0)
    for name in ("train/scene-0000.npz", "test/scene-0001.npz", "manifest.json"):
        assert (out / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name


@pytest.mark.parametrize("stage, args, expected", [
    ("predict-map", ["--checkpoint", "map.pt", "--data", "d", "--out", "maps/pred.jsonl"],
     ["predict-map", "--workers", "1", "--checkpoint", "map.pt", "--data", "d", "--out",
      "maps/pred.shard-2-of-4.jsonl", "--shard", "2/4"]),
    ("closed-loop", ["--map-source", "gt", "--episodes", "8", "--out", "runs/cl", "--workers", "3"],
     ["closed-loop", "--workers", "1", "--map-source", "gt", "--episodes", "8", "--out", "runs/cl", "--workers", "3",
      "--shard", "2/4"]),
])
def test_each_task_runs_its_shard_and_predicted_maps_get_a_file_of_their_own(stage, args, expected):
    done = _task(3, 4, stage, *args, program="echo", SLURM_ARRAY_TASK_MIN="1")   # --array=1-4: the third task
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == expected


@pytest.mark.parametrize("stage, env, message", [
    ("train-map", {}, "train-map has no --shard"),
    ("generate", {"SLURM_ARRAY_TASK_ID": ""}, "not a job array task"),
])
def test_a_stage_without_shards_or_a_task_outside_an_array_is_refused(stage, env, message):
    done = _task(0, 2, stage, "--out", "x", program="echo", **env)
    assert done.returncode != 0 and message in done.stderr and not done.stdout
