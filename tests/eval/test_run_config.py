"""RunConfig: the tables as written, one typed section per table, parsed where it is first read."""
import pytest

from eval.run_config import RunConfig
from vmn.config import ConfigError


def test_sections_are_the_owning_packages_dataclasses_filled_from_the_tables():
    config = RunConfig({"benchmark": {"workers": 3}, "sensors": {"image_width": 64},
                        "forecast_model": {"num_modes": 4}, "data": {"test_scenes": 5}})
    assert config.benchmark.workers == 3
    assert config.sensors.image_width == 64 and config.sensors.image_height == 90   # the rest: defaults
    assert config.forecast_model.num_modes == 4
    assert config.data.test_scenes == 5
    assert config.benchmark is config.benchmark   # parsed once


def test_a_changed_config_is_a_new_one_and_the_tables_stay_as_written():
    config = RunConfig({"benchmark": {"workers": 2, "perturbations": ["dropout"]}})
    more = config.with_table("benchmark", workers=4)
    assert (config.benchmark.workers, more.benchmark.workers) == (2, 4)
    assert more.table("benchmark") == {"workers": 4, "perturbations": ["dropout"]}
    config.tables["benchmark"]["workers"] = 9          # a copy: nothing changes
    config.table("benchmark")["perturbations"].append("truncation")
    assert config.tables == {"benchmark": {"workers": 2, "perturbations": ["dropout"]}}
    assert config.with_tables(planner={"horizon": 3.0}).tables == {**config.tables, "planner": {"horizon": 3.0}}
    assert RunConfig(config.tables) == config != more


def test_a_bad_table_fails_when_its_section_is_read_naming_it():
    config = RunConfig({"planner": {"horizon_s": 3.0}, "benchmark": {"workers": 2}})
    assert config.benchmark.workers == 2               # a command that never reads [planner] runs
    with pytest.raises(ConfigError, match=r"\[planner\] unknown key 'horizon_s'"):
        config.planner
    with pytest.raises(ConfigError, match="benchmark.workers: expected int"):
        RunConfig({"benchmark": {"workers": "2"}}).benchmark


def test_closed_loop_episodes_is_read_apart_from_how_an_episode_is_driven():
    config = RunConfig({"closed_loop": {"episodes": 7, "duration_s": 4.0}})
    assert config.closed_loop_episodes == 7 and config.closed_loop.duration_s == 4.0
    assert RunConfig().closed_loop_episodes is None
    with pytest.raises(ConfigError, match="closed_loop.episodes: expected int"):
        RunConfig({"closed_loop": {"episodes": 2.5}}).closed_loop_episodes


def test_map_inference_names_only_the_inference_settings_the_config_sets():
    assert RunConfig().map_inference is None
    named = RunConfig({"map_model": {"detector": {"score_threshold": 0.2}}}).map_inference
    assert named == {"detector": {"score_threshold": 0.2}, "generator": {}}


def test_the_closed_loops_render_the_sensors_of_the_config(tmp_path, monkeypatch):
    """`vmnbench run` and `vmnbench closed-loop` hand the live map model the [sensors] the config
    names (they used to be handed the defaults whatever the table said)."""
    import eval.closed_loop_settings
    import sim.closedloop.runner
    from eval.cli import main
    from eval.run_context import RunContext
    from eval.stages import Stages

    seen = []

    def stop(*args, sensors, **kwargs):
        seen.append(sensors)
        raise ValueError("stopped here")

    config = RunConfig({"sensors": {"image_width": 64, "image_height": 36}})
    monkeypatch.setattr(eval.closed_loop_settings, "run_closed_loop_settings", stop)
    run = RunContext(config, ("ped_crossing", "divider", "boundary"), 0, tmp_path, Stages(tmp_path), print)
    with pytest.raises(ValueError, match="stopped here"):
        eval.closed_loop_settings.closed_loop_settings(run, {"none": None, "gt": None}, None, {})

    def drive(loop_config, seeds, forecaster, planner, map_model, sensors, *args, **kwargs):
        seen.append(sensors)
        raise ValueError("stopped here")

    monkeypatch.setattr(sim.closedloop.runner, "drive_episodes", drive)
    assert main(["closed-loop", "--map-source", "gt", "--episodes", "1", "--out", str(tmp_path / "cl"),
                 "--set", "sensors.image_width=64", "--set", "sensors.image_height=36"]) == 2
    assert [(s.image_width, s.image_height) for s in seen] == [(64, 36), (64, 36)]
