import json

import pytest

from eval.cli import main
from sim.dataset import REPO_ROOT

QUICK = str(REPO_ROOT / "configs" / "quick.toml")


@pytest.mark.slow
def test_generate_and_viz_commands(tmp_path, capsys):
    out = tmp_path / "data"
    code = main(["generate", "--config", QUICK, "--out", str(out),
                 "--set", "data.train_scenes=1", "--set", "data.val_scenes=0", "--set", "data.test_scenes=1"])
    assert code == 0
    assert "test: 1 scenes" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["data"]["train_scenes"] == 1
    png = tmp_path / "frame.png"
    assert main(["viz", "--data", str(out), "--frame", "0", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_generate_only_some_splits(tmp_path, capsys):
    out = tmp_path / "data"
    sizes = ["--set", "data.train_scenes=1", "--set", "data.val_scenes=0", "--set", "data.test_scenes=1"]
    assert main(["generate", "--config", QUICK, "--out", str(out), "--splits", "test", *sizes]) == 0
    printed = capsys.readouterr().out
    assert "test: 1 scenes" in printed and "train: 0 scenes" in printed
    # val has no scenes in this config, so it is complete too
    assert json.loads((out / "manifest.json").read_text())["generated_splits"] == ["val", "test"]
    assert main(["generate", "--config", QUICK, "--out", str(out), *sizes]) == 0
    assert "train: 1 scenes" in capsys.readouterr().out
    assert "generated_splits" not in json.loads((out / "manifest.json").read_text())


def test_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    with pytest.raises(SystemExit, match="2"):   # argparse's usage error
        main(["generate", "--config", QUICK, "--out", str(tmp_path), "--workers", "0"])
    assert "--workers: expected at least 1" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path / "x"), "--set", "data.bogus=1"]) == 2
    assert "unknown key" in capsys.readouterr().err
    assert main(["viz", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "a.png")]) == 2


@pytest.mark.slow
def test_generate_again_rebuilds_the_damaged_shard_the_reader_refuses(tmp_path, capsys):
    from vmn.datasets import open_dataset

    out = tmp_path / "data"
    sizes = ["--set", "data.train_scenes=1", "--set", "data.val_scenes=0", "--set", "data.test_scenes=1"]
    assert main(["generate", "--config", QUICK, "--out", str(out), *sizes]) == 0
    shard = out / "test" / "scene-0001.npz"
    whole = shard.read_bytes()
    shard.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match="damaged shard.*vmnbench generate --out .* --splits test"):
        open_dataset(out, "test")[0]
    capsys.readouterr()
    assert main(["generate", "--config", QUICK, "--out", str(out), "--splits", "test", *sizes]) == 0
    assert shard.read_bytes() == whole
    assert len(open_dataset(out, "test")) > 0
