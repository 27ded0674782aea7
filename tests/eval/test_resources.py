"""The shipped configs and checkpoints are found from any working directory (eval/resources.py)."""
from pathlib import Path

import pytest

from eval.cli import main
from eval.config import load_config
from eval.resources import presets, resolve_config, resolve_path, shipped_dir

ROOT = Path(__file__).resolve().parents[2]


def test_the_installed_copies_hold_the_repositorys_files():
    # An editable install (scripts/setup.sh) maps the resource packages onto the checkout's
    # folders; a plain one copies them (.ci/run checks that one from an empty folder).
    assert presets() == ["default", "large", "paper", "quick"]
    for name in ("configs/quick.toml", "checkpoints/default/map.json"):
        folder, _, rest = name.partition("/")
        assert (shipped_dir(folder) / rest).read_bytes() == (ROOT / name).read_bytes()


def test_a_path_of_the_working_directory_wins_over_the_shipped_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_path("checkpoints/default") == shipped_dir("checkpoints") / "default"
    assert resolve_path("./configs/quick.toml") == shipped_dir("configs") / "quick.toml"
    (tmp_path / "checkpoints" / "default").mkdir(parents=True)
    assert resolve_path("checkpoints/default") == Path("checkpoints/default")
    # Neither here nor shipped, or outside the shipped folders: as given, for the error to name it.
    assert resolve_path("checkpoints/paper") == Path("checkpoints/paper")
    assert resolve_path("baselines/default.json") == Path("baselines/default.json")
    assert resolve_path(tmp_path / "nowhere") == tmp_path / "nowhere"


def test_a_bare_preset_name_is_the_shipped_preset_unless_a_file_has_that_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("default", "default.toml", "configs/default.toml"):
        assert resolve_config(name) == shipped_dir("configs") / "default.toml"
    assert resolve_config("nosuch") == Path("nosuch")
    (tmp_path / "quick").write_text("[data]\ntrain_scenes = 7\n")
    assert resolve_config("quick") == Path("quick")
    assert load_config("quick").data.train_scenes == 7


def test_load_config_reads_a_preset_by_name_and_names_the_presets_when_it_finds_none(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_config("quick").preset.smoke_test
    assert not load_config("default").preset.smoke_test
    with pytest.raises(ValueError,
                       match=r"nosuch: no such config file \(the shipped presets: default, large, paper, quick\)"):
        load_config("nosuch")
    with pytest.raises(ValueError, match=r"\[preset\] unknown key 'smoke'"):
        load_config("quick", ["preset.smoke=true"]).preset


def test_the_command_line_takes_a_preset_by_name_from_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    maps = ["--pred", str(ROOT / "examples" / "pred.jsonl"), "--gt", str(ROOT / "examples" / "gt.jsonl")]
    assert main(["evaluate", "--config", "quick", *maps, "--out", "out"]) == 0
    assert (tmp_path / "out" / "metrics.json").is_file()
    assert main(["evaluate", "--config", "nosuch", *maps, "--out", "out"]) == 2
    assert "nosuch: no such config file (the shipped presets: default, large, paper, quick)" in capsys.readouterr().err


def test_a_config_with_a_base_overrides_the_base_key_by_key(tmp_path):
    (tmp_path / "parent.toml").write_text("[data]\ntrain_scenes = 7\ntest_scenes = 3\n[sensors]\nlidar = false\n")
    (tmp_path / "child.toml").write_text("[preset]\nbase = 'parent.toml'\n[data]\ntest_scenes = 30\n")
    config = load_config(tmp_path / "child.toml", ["data.train_scenes=8"])
    assert config.tables == {"data": {"train_scenes": 8, "test_scenes": 30}, "sensors": {"lidar": False}, "preset": {}}


def test_the_large_preset_is_the_default_with_more_test_scenes_and_episodes():
    default, large = load_config("default").tables, load_config("large").tables
    assert large["data"].pop("test_scenes") > default["data"].pop("test_scenes")
    assert large["benchmark"].pop("closed_loop_episodes") >= 100
    default["benchmark"].pop("closed_loop_episodes")
    large.pop("preset")
    assert large == default


@pytest.mark.parametrize("base, message", [("nosuch.toml", "no such config file"), ("", "a config's name or path"),
                                           ("child.toml", "makes a cycle")])
def test_a_bad_base_is_refused(tmp_path, base, message):
    from vmn.config import ConfigError

    (tmp_path / "child.toml").write_text(f"[preset]\nbase = '{base}'\n")
    with pytest.raises(ConfigError, match=message):
        load_config(tmp_path / "child.toml")
