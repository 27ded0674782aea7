"""``--shard i/N``: parsing, partitioning, and sharded stages that merge into the unsharded result."""
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vmn.io import read_maps, write_maps
from vmn.shards import ShardView, parse_shard, shard_items, shard_suffix
from vmn.types import MapElement, VectorMap


def test_parse_shard_accepts_i_of_n_and_rejects_the_rest():
    assert parse_shard("0/4") == (0, 4) and parse_shard("3/4") == (3, 4) and parse_shard(None) is None
    for bad in ("4/4", "-1/4", "1", "a/b", "1/0", "1/2/3", ""):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard(bad)


@given(st.integers(0, 60), st.integers(1, 9))
def test_shards_partition_the_work_in_order(length, count):
    items = list(range(length))
    parts = [shard_items(items, (i, count)) for i in range(count)]
    assert sorted(x for part in parts for x in part) == items
    assert all(part == sorted(part) for part in parts)
    assert max(len(p) for p in parts) - min(len(p) for p in parts) <= 1
    assert [list(ShardView(items, (i, count))) for i in range(count)] == parts
    assert shard_items(items, None) == items and shard_suffix(None) == ""


def _map(frame_id):
    return VectorMap(frame_id, [MapElement("divider", np.array([[0.0, 0.0], [1.0, 0.0]]))])


def test_map_files_of_shards_read_as_one_and_duplicates_are_refused(tmp_path):
    write_maps(tmp_path / "a.jsonl", [_map("s/0"), _map("s/2")])
    write_maps(tmp_path / "b.jsonl", [_map("s/1")])
    assert [m.frame_id for m in read_maps(tmp_path / "a.jsonl", tmp_path / "b.jsonl")] == ["s/0", "s/2", "s/1"]
    with pytest.raises(ValueError, match="duplicate frame 's/0'"):
        read_maps(tmp_path / "a.jsonl", tmp_path / "a.jsonl")


@pytest.mark.slow
def test_sharded_generation_merges_into_the_unsharded_dataset(tmp_path):
    from sim.dataset import generate_dataset, quick_config

    config = quick_config()
    plain = generate_dataset(config, tmp_path / "plain", seed=0)
    assert generate_dataset(config, tmp_path / "sharded", seed=0, shard=(0, 2)) is None
    assert not (tmp_path / "sharded" / "manifest.json").exists()
    merged = generate_dataset(config, tmp_path / "sharded", seed=0, shard=(1, 2))
    assert merged is not None and merged["splits"] == plain["splits"]
    assert (tmp_path / "sharded" / "manifest.json").read_bytes() == (tmp_path / "plain" / "manifest.json").read_bytes()


@pytest.mark.slow
def test_closed_loop_shards_merge_into_the_unsharded_episodes(tmp_path, capsys):
    from eval.cli import main

    common = ["closed-loop", "--config", "configs/quick.toml", "--map-source", "gt", "--episodes", "3",
              "--plots", "0", "--set", "closed_loop.duration_s=1.0"]
    assert main(common + ["--out", str(tmp_path / "plain")]) == 0
    assert main(common + ["--out", str(tmp_path / "sharded"), "--shard", "1/2"]) == 0
    assert "waiting for the other shards" in capsys.readouterr().out
    assert not (tmp_path / "sharded" / "metrics.json").exists()
    assert main(common + ["--out", str(tmp_path / "sharded"), "--shard", "0/2"]) == 0

    def scores(folder):
        rows = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]
        return [(r["seed"], r["score"], r["progress_m"]) for r in rows]

    assert [seed for seed, _, _ in scores(tmp_path / "sharded")] == [0, 1, 2]
    assert scores(tmp_path / "sharded") == scores(tmp_path / "plain")
    a = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    b = json.loads((tmp_path / "sharded" / "metrics.json").read_text())
    assert a["closed_loop"] == b["closed_loop"]
    capsys.readouterr()
    assert main(common + ["--out", str(tmp_path / "bad"), "--shard", "2/2"]) == 2
    assert "--shard '2/2'" in capsys.readouterr().err


@pytest.mark.slow
def test_an_interrupted_closed_loop_run_resumes_without_redriving(tmp_path, capsys, monkeypatch):
    """Episodes reach disk as they end; --resume keeps them and drives the rest, and the
    result equals an uninterrupted run. A changed config starts afresh."""
    import sim.closedloop.runner as runner
    from eval.cli import main

    common = ["closed-loop", "--config", "configs/quick.toml", "--map-source", "gt", "--episodes", "3",
              "--plots", "0", "--set", "closed_loop.duration_s=1.0"]
    assert main(common + ["--out", str(tmp_path / "plain")]) == 0
    drive = runner.drive_episodes

    def interrupted(*args, **kwargs):
        for k, item in enumerate(drive(*args, **kwargs)):
            if k == 2:
                raise KeyboardInterrupt
            yield item

    monkeypatch.setattr(runner, "drive_episodes", interrupted)
    assert main(common + ["--out", str(tmp_path / "cut")]) == 130  # Ctrl-C
    monkeypatch.setattr(runner, "drive_episodes", drive)
    assert len((tmp_path / "cut" / "episodes.progress.jsonl").read_text().splitlines()) == 3  # key + 2
    capsys.readouterr()
    assert main(common + ["--out", str(tmp_path / "cut"), "--resume"]) == 0
    assert "resuming: 2 of 3 episodes already driven" in capsys.readouterr().out

    def scores(folder):
        rows = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]
        return [(r["seed"], r["score"], r["progress_m"]) for r in rows]

    assert scores(tmp_path / "cut") == scores(tmp_path / "plain")
    assert not (tmp_path / "cut" / "episodes.progress.jsonl").exists()
    monkeypatch.setattr(runner, "drive_episodes", interrupted)
    assert main(common + ["--out", str(tmp_path / "other")]) == 130
    monkeypatch.setattr(runner, "drive_episodes", drive)
    assert main(common + ["--out", str(tmp_path / "other"), "--resume", "--set", "closed_loop.vehicles_count=3"]) == 0
    assert "starting afresh" in capsys.readouterr().out
