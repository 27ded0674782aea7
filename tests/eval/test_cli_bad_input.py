"""Bad input shared by the commands: one line naming what is wrong, exit status 2."""
import json

import pytest

from eval.cli import main
from vmn.io import write_maps
from vmn.types import VectorMap, Window


@pytest.mark.parametrize("seed", ["-3", str(2 ** 64)])
def test_a_seed_out_of_range_is_refused_by_name(tmp_path, capsys, seed):
    """closed-loop --seed -3 crashed in gymnasium with a traceback; generate named no option."""
    for command in (["closed-loop", "--episodes", "1"], ["generate"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*command, "--seed", seed, "--out", str(tmp_path / "out")])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert f"argument --seed: expected an integer from 0 to 4294967295, got {seed}" in err
    assert not (tmp_path / "out").exists()


def test_a_utf16_maps_file_is_named(tmp_path, capsys):
    maps = tmp_path / "maps.jsonl"
    write_maps(maps, [VectorMap("a/1", [], Window())])
    utf16 = tmp_path / "utf16.jsonl"
    utf16.write_text(maps.read_text(), encoding="utf-16")
    for pred, gt in ((utf16, maps), (maps, utf16)):
        assert main(["evaluate", "--pred", str(pred), "--gt", str(gt), "--out", str(tmp_path / "e")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{utf16}: not a UTF-8 text file" in err


def test_a_utf16_baseline_is_named(tmp_path, capsys):
    baseline = tmp_path / "baseline.json"
    baseline.write_text(json.dumps({"schema_version": 1, "metrics": {}}), encoding="utf-16")
    (tmp_path / "metrics.json").write_text(json.dumps({"schema_version": 1}))
    assert main(["regress", "--baseline", str(baseline), "--run", str(tmp_path / "metrics.json")]) == 2
    assert f"{baseline}: not a UTF-8 text file" in capsys.readouterr().err


def test_a_folder_given_for_a_file_says_so(tmp_path, capsys):
    folder = tmp_path / "folder"
    folder.mkdir()
    maps = tmp_path / "maps.jsonl"
    write_maps(maps, [VectorMap("a/1", [], Window())])
    cases = [
        (["evaluate", "--pred", str(folder), "--gt", str(maps), "--out", str(tmp_path / "e")], "file"),
        (["generate", "--config", str(folder), "--out", str(tmp_path / "g")], "config file"),
        (["predict-map", "--checkpoint", str(folder), "--data", str(tmp_path), "--out", str(tmp_path / "p.jsonl")],
         "checkpoint file"),
        (["closed-loop", "--map-source", "gt", "--forecaster", str(folder), "--episodes", "1",
          "--out", str(tmp_path / "c")], "checkpoint file"),
    ]
    for argv, what in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{folder}: a directory, not a {what}" in err, err


@pytest.mark.parametrize("episodes, message", [("0", "--episodes: need at least 1, got 0"),
                                               ("2.5", "closed_loop.episodes: expected int, got 2.5")])
def test_a_bad_episode_count_in_the_config_is_refused(tmp_path, capsys, episodes, message):
    assert main(["closed-loop", "--set", f"closed_loop.episodes={episodes}", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
