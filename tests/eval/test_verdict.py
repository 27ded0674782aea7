"""The report's verdict: each target judged from hand-built metrics, met and missed."""
import copy

import pytest

from eval.report import render_report
from eval.verdict import check_targets, headline, render_verdict

#: A run that meets every target: ordered, well apart, the paper's gap closure exceeded.
GOOD = {
    "map": {"chamfer": {"per_class": {"divider": {"AP": 0.8}}, "mAP": 0.8, "thresholds": [0.5, 1.0, 1.5]}},
    "forecasting": {
        "none": {"minADE": 1.0, "minFDE": 2.0, "MR": 0.30, "ci95": {"minFDE": [1.9, 2.1]}},
        "pred": {"minADE": 0.82, "minFDE": 1.6, "MR": 0.21, "ci95": {"minFDE": [1.5, 1.7]}},
        "gt": {"minADE": 0.8, "minFDE": 1.2, "MR": 0.20, "ci95": {"minFDE": [1.1, 1.3]}},
    },
    "gap_closure": {"minADE": 0.9, "minFDE": 0.6, "MR": 0.9},
    "paired": {"pred_vs_none": {"minFDE": {"mean_diff": -0.4, "ci95": [-0.5, -0.3], "p_value": 0.0001}}},
    "sensitivity": {"spearman_map_vs_minFDE": -0.95, "curves": {
        "dropout": [{"strength": 1.0, "mAP": 0.0, "minFDE": 3.0}, {"strength": 0.5, "mAP": 0.5, "minFDE": 1.5}],
        "vertex_jitter": [{"strength": 0.5, "mAP": 0.9, "minFDE": 1.25}]}},
}


def _judged(metrics):
    return {check.name: check.met for check in check_targets(metrics)}


def test_a_run_that_meets_every_target():
    checks = check_targets(GOOD)
    assert len(checks) == 4 and all(check.met for check in checks)
    text = headline(GOOD)
    assert "1.600 m, against 2.000 m" in text and "(Chamfer mAP 80.0)" in text
    assert "recovers 60% of" in text and "significant: the predicted map helps" in text


@pytest.mark.parametrize("path, value, target", [
    (("forecasting", "pred", "ci95", "minFDE"), [1.5, 1.95], "ordering"),   # pred's interval reaches none's
    (("forecasting", "pred", "ci95", "minFDE"), [1.25, 1.7], "ordering"),   # ... or the ground truth's
    (("gap_closure", "MR"), 0.87, "gap_closure"),                                  # one metric below the paper
    (("gap_closure", "minFDE"), None, "gap_closure"),                              # the GT map did not help at all
    (("sensitivity", "spearman_map_vs_minFDE"), -0.89, "spearman"),
    (("sensitivity", "spearman_map_vs_minFDE"), None, "spearman"),
])
def test_each_target_can_be_missed(path, value, target):
    metrics = copy.deepcopy(GOOD)
    node = metrics
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    judged = _judged(metrics)
    assert judged.pop(target) is False
    assert all(judged.values()), "only the changed target is missed"


@pytest.mark.parametrize("first_strength_minFDE", [1.2, 1.1])   # equal to the GT map's, or below it
def test_a_family_that_does_not_rise_from_the_ground_truth_map_is_named(first_strength_minFDE):
    metrics = copy.deepcopy(GOOD)
    metrics["sensitivity"]["curves"]["vertex_jitter"][0]["minFDE"] = first_strength_minFDE
    check = next(c for c in check_targets(metrics) if c.name == "monotone")
    assert not check.met and check.measured == "not monotone in vertex_jitter (of 2)"


@pytest.mark.parametrize("mean_diff, p_value, finding", [
    (-0.4, 0.2, "is not significant"), (+0.3, 0.01, "significant: the predicted map hurts")])
def test_the_headline_says_whether_the_predicted_map_helps(mean_diff, p_value, finding):
    metrics = copy.deepcopy(GOOD)
    metrics["paired"]["pred_vs_none"]["minFDE"].update(mean_diff=mean_diff, p_value=p_value)
    metrics["gap_closure"]["minFDE"] = -0.1
    text = headline(metrics)
    assert finding in text and "recovers none of" in text and "gap closure -0.10" in text


def test_a_missed_ordering_says_how_many_samples_it_would_take():
    """none 2.0 [1.9, 2.1], GT 1.8 [1.7, 1.9], pred [1.8, 2.0]: the intervals need a gap of
    0.1 + 0.2 + 0.1 = 0.4 m and have 0.2 m, so 4x the samples."""
    metrics = copy.deepcopy(GOOD)
    metrics["forecasting"]["none"]["num_samples"] = 1000
    metrics["forecasting"]["gt"].update(minFDE=1.8, ci95={"minFDE": [1.7, 1.9]})
    metrics["forecasting"]["pred"].update(minFDE=1.9, ci95={"minFDE": [1.8, 2.0]})
    check = next(c for c in check_targets(metrics) if c.name == "ordering")
    assert not check.met
    assert ("a gap of 0.400 m, against 0.200 m: about 4.0x the samples (~4,000 samples) if the gap holds"
            in check.measured)
    metrics["forecasting"]["gt"].update(minFDE=2.05, ci95={"minFDE": [1.95, 2.15]})
    check = next(c for c in check_targets(metrics) if c.name == "ordering")
    assert "no test split gives this ordering" in check.measured


def test_a_ground_truth_map_that_hurts_meets_no_gap_closure_target():
    """none 1.5, GT 1.6, pred 1.7: the closure ratio is 2.0, yet neither map recovered anything."""
    metrics = copy.deepcopy(GOOD)
    metrics["forecasting"]["none"]["minFDE"], metrics["forecasting"]["gt"]["minFDE"] = 1.5, 1.6
    metrics["forecasting"]["pred"]["minFDE"], metrics["gap_closure"]["minFDE"] = 1.7, 2.0
    check = next(c for c in check_targets(metrics) if c.name == "gap_closure")
    assert not check.met and "the ground-truth map does not lower minFDE" in check.measured
    text = headline(metrics)
    assert "does not help here" in text and "recovers" not in text
    assert _judged({"gap_closure": {}}) == {}


def test_a_nan_metric_decides_nothing():
    metrics = copy.deepcopy(GOOD)
    metrics["forecasting"]["gt"]["minFDE"] = float("nan")
    assert headline(metrics) is None
    assert {c.name for c in check_targets(metrics)} == {"gap_closure", "spearman"}
    metrics = copy.deepcopy(GOOD)
    metrics["sensitivity"]["curves"]["dropout"][0]["minFDE"] = float("nan")
    assert next(c for c in check_targets(metrics) if c.name == "monotone").met is False


def test_a_run_without_the_metrics_has_no_verdict():
    assert render_verdict({"map": GOOD["map"]}) == []
    partial = {"forecasting": {"none": GOOD["forecasting"]["none"]}, "gap_closure": GOOD["gap_closure"]}
    assert headline(partial) is None and [c.name for c in check_targets(partial)] == ["gap_closure"]


def test_the_verdict_opens_the_report():
    text = render_report(GOOD)
    assert text.index("## Verdict") < text.index("## Map quality") < text.index("## Motion forecasting")
    row = next(line for line in text.splitlines() if "Spearman rho" in line)
    assert row.replace("\\|", "").count("|") == 4, "the escaped bars do not split the table's cells"


def test_a_smoke_test_run_says_so_before_anything_else():
    from eval.verdict import SMOKE_TEST, render_verdict

    metrics = {"run": {"smoke_test": True},
               "forecasting": {"none": {"minFDE": 2.0}, "gt": {"minFDE": 1.5}, "pred": {"minFDE": 1.8}}}
    assert render_verdict(metrics)[2] == SMOKE_TEST
    assert SMOKE_TEST not in render_verdict({**metrics, "run": {"smoke_test": False}})


def test_no_share_of_a_gain_that_is_not_significant_is_claimed():
    from eval.verdict import headline

    metrics = {"forecasting": {"none": {"minFDE": 1.536}, "gt": {"minFDE": 1.534}, "pred": {"minFDE": 1.575}},
               "gap_closure": {"minFDE": -21.3},
               "paired": {"gt_vs_none": {"minFDE": {"mean_diff": -0.002, "ci95": [-0.09, 0.08], "p_value": 0.96}}}}
    text = headline(metrics)
    assert "is not significant, so a share of it recovered (gap closure) would say nothing" in text
    assert "recovers" not in text


def test_the_bev_settings_get_a_sentence_naming_the_best_consumer():
    metrics = copy.deepcopy(GOOD)
    assert "BEV" not in headline(metrics)       # a run without the BEV settings says nothing of them
    metrics["forecasting"]["pred+bev"] = {"minADE": 0.8, "minFDE": 1.45, "MR": 0.2}
    metrics["forecasting"]["bev"] = {"minADE": 0.9, "minFDE": 1.8, "MR": 0.25}
    metrics["paired"]["pred+bev_vs_pred"] = {"minFDE": {"mean_diff": -0.15, "ci95": [-0.2, -0.1], "p_value": 0.001}}
    metrics["paired"]["bev_vs_none"] = {"minFDE": {"mean_diff": -0.2, "ci95": [-0.45, 0.05], "p_value": 0.2}}
    text = headline(metrics)
    assert ("BEV features on top of its vector map, against the vector map alone: -0.150 m (95% [-0.200, -0.100], "
            "p = 0.001), the BEV features help.") in text
    assert "The BEV features alone, against trajectories only: -0.200 m" in text and "p = 0.2), not significant" in text
    assert "its vector map and its BEV features gives the lowest minFDE (1.450 m)" in text
    metrics["forecasting"]["pred+bev"]["minFDE"] = float("nan")     # a NaN setting is never the best
    assert "its vector map gives the lowest minFDE (1.600 m)" in headline(metrics)
