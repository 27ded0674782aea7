"""The coherent-vs-flickering pair of ``vmnbench run`` (eval/flicker.py)."""
import dataclasses

import pytest

from eval.benchmark_config import BenchmarkConfig
from eval.flicker import flicker_comparison, flicker_settings, flicker_strength, setting_names
from vmn.config import ConfigError, from_dict


def _bench(**table):
    return from_dict(BenchmarkConfig, {"closed_loop_flicker": True, **table}, "benchmark")


def test_the_pair_is_off_by_default_and_adds_nothing():
    bench = from_dict(BenchmarkConfig, {}, "benchmark")
    assert not bench.closed_loop_flicker
    assert flicker_settings(bench) == {} and flicker_comparison(bench, {}) is None


def test_a_lateral_shift_at_a_swept_strength_adds_only_the_flickering_setting():
    bench = _bench(closed_loop_strengths=[0.5, 1.0, 1.5])
    assert flicker_strength(bench) == 1.0
    assert setting_names(bench) == ("lateral_shift@1", "lateral_shift@1 flickering")
    assert flicker_settings(bench) == {"lateral_shift@1 flickering": {
        "map_source": "perturbed", "perturbation": "lateral_shift", "strength": 1.0,
        "perturbation_draws": "flickering"}}


def test_another_perturbation_or_strength_adds_its_coherent_setting_too():
    bench = _bench(closed_loop_perturbation="dropout", closed_loop_strengths=[0.2, 0.4])
    assert flicker_strength(bench) == 0.4   # the upper middle of an even number
    assert list(flicker_settings(bench)) == ["dropout@0.4 coherent", "dropout@0.4 flickering"]
    bench = _bench(closed_loop_flicker_strength=0.75)
    assert list(flicker_settings(bench)) == ["lateral_shift@0.75 coherent", "lateral_shift@0.75 flickering"]


@pytest.mark.parametrize("table, message", [
    ({"closed_loop_perturbation": "truncation"}, "has no coherent variant"),
    ({"closed_loop_flicker_strength": -1.0}, "closed_loop_flicker_strength: expected a strength above 0"),
    ({"closed_loop_strengths": []}, "which is empty"),
])
def test_bad_pairs_are_refused_when_the_config_is_read(table, message):
    with pytest.raises(ConfigError, match=message):
        _bench(**table)


@pytest.mark.slow
def test_the_comparison_pairs_the_episodes_of_a_real_closed_loop():
    """Through the runner the benchmark uses: the names match, the differences are per episode."""
    from sim.closedloop.env import ClosedLoopConfig
    from sim.closedloop.runner import run_closed_loop_settings

    bench = _bench(closed_loop_strengths=[1.0], closed_loop_episodes=2)
    base = ClosedLoopConfig(scenarios=("highway",), duration_s=1.5, vehicles_count=3, lanes=2)
    settings = {"lateral_shift@1": {"map_source": "perturbed", "perturbation": "lateral_shift", "strength": 1.0},
                **flicker_settings(bench)}
    runs = {name: (dataclasses.replace(base, **overrides), None) for name, overrides in settings.items()}
    results = run_closed_loop_settings(runs, bench.closed_loop_episodes, seed=3, progress=False)
    comparison = flicker_comparison(bench, results, seed=0)
    assert comparison["episodes"] == 2 and comparison["coherent"] == "lateral_shift@1"
    scores = [[e["score"] for e in results[name]["episodes"]] for name in ("lateral_shift@1",
                                                                             "lateral_shift@1 flickering")]
    assert comparison["paired"]["score"]["mean_diff"] == pytest.approx(sum(scores[1]) / 2 - sum(scores[0]) / 2)
    assert set(comparison["paired"]) == {"score", "comfort", "progress"}
    flickering, coherent = comparison["consistency"]["flickering"], comparison["consistency"]["coherent"]
    assert flickering["persistence"] < coherent["persistence"]
    reordered = {**results["lateral_shift@1"], "episodes": results["lateral_shift@1"]["episodes"][::-1]}
    with pytest.raises(ValueError, match="drove other episodes"):
        flicker_comparison(bench, {**results, "lateral_shift@1": reordered})


@pytest.mark.slow
def test_a_run_closed_loop_with_the_pair_drives_it_and_reports_it(tmp_path):
    """``eval.closed_loop_settings`` with the pair on: the flickering row beside the coherent one."""
    from eval.closed_loop_settings import closed_loop_settings
    from eval.run_config import RunConfig
    from eval.run_context import RunContext
    from eval.stages import Stages

    config = RunConfig({"closed_loop": {"scenarios": ["highway"], "duration_s": 1.0, "vehicles_count": 3, "lanes": 2},
                        "benchmark": {"closed_loop_flicker": True, "closed_loop_strengths": [1.0],
                                      "closed_loop_episodes": 1}})
    run = RunContext(config, ("ped_crossing", "divider", "boundary"), 0, tmp_path, Stages(tmp_path), print)
    summaries, flicker = closed_loop_settings(run, {"none": None, "gt": None}, None, {})
    assert list(summaries) == ["gt", "none", "lateral_shift@1", "lateral_shift@1 flickering"]
    assert flicker["coherent"] == "lateral_shift@1" and flicker["episodes"] == 1
    assert summaries["gt"]["consistency"]["persistence"] > 0.9
    assert summaries["none"]["consistency"]["persistence"] is None
    off_run = dataclasses.replace(run, config=config.with_table("benchmark", closed_loop_flicker=False))
    off = closed_loop_settings(off_run, {"none": None, "gt": None}, None, {})
    assert off[1] is None and list(off[0]) == ["gt", "none", "lateral_shift@1"]
