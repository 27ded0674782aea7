import json
from importlib.metadata import entry_points

import pytest

from eval.cli import main
from eval.pytest_plugin import check_regression
from eval.regress import BaselineError, compare, new_baseline, read_baseline

RUN = {"schema_version": 1,
       "map": {"chamfer": {"mAP": 0.40, "per_class": {"divider": {"AP": 0.5}}}},
       "forecasting": {"none": {"minFDE": 2.00, "MR": 0.30, "ci95": {"minFDE": [1.9, 2.1]}},
                       "pred": {"minFDE": 1.60, "MR": 0.20}}}


def write_run(tmp_path, metrics, name="run"):
    run = tmp_path / name
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


@pytest.fixture
def baseline(tmp_path):
    path = tmp_path / "baseline.json"
    assert main(["regress", "--baseline", str(path), "--run", str(write_run(tmp_path, RUN)), "--update"]) == 0
    return path


def test_update_tracks_the_default_metrics(baseline):
    tracked = read_baseline(baseline)
    assert set(tracked) == {"map.chamfer.mAP", "forecasting.none.minFDE", "forecasting.none.MR",
                            "forecasting.pred.minFDE", "forecasting.pred.MR"}
    assert tracked["forecasting.pred.minFDE"] == {"value": 1.6, "better": "lower", "abs_tol": 0.02,
                                                  "rel_tol": 0.03}
    assert tracked["map.chamfer.mAP"]["better"] == "higher"


def test_the_bev_settings_are_tracked_too(tmp_path):
    run = json.loads(json.dumps(RUN))
    run["forecasting"]["pred+bev"] = {"minFDE": 1.5, "MR": 0.19}
    path = tmp_path / "baseline.json"
    assert main(["regress", "--baseline", str(path), "--run", str(write_run(tmp_path, run)), "--update"]) == 0
    assert {"forecasting.pred+bev.minFDE", "forecasting.pred+bev.MR"} <= set(read_baseline(path))


def degraded(**changes):
    run = json.loads(json.dumps(RUN))
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = run
        for part in parents:
            node = node[part]
        node[leaf] = value
    return run


@pytest.mark.parametrize("changes, expected", [
    ({}, 0),
    ({"forecasting__pred__minFDE": 1.62}, 0),          # noise: within max(0.02, 3%)
    ({"forecasting__pred__minFDE": 1.75}, 1),          # a real regression
    ({"map__chamfer__mAP": 0.30}, 1),                  # higher is better here
    ({"map__chamfer__mAP": 0.60}, 0),                  # an improvement passes
])
def test_gate_exit_status(tmp_path, baseline, capsys, changes, expected):
    run = write_run(tmp_path, degraded(**changes), "candidate")
    assert main(["regress", "--baseline", str(baseline), "--run", str(run)]) == expected
    out = capsys.readouterr().out
    assert "forecasting.pred.minFDE" in out
    assert ("REGRESSION" in out) == (expected == 1)


def test_missing_metric_fails_and_tolerance_scale_applies(tmp_path, baseline):
    run = degraded()
    del run["forecasting"]["pred"]
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, run, "a"))]) == 1
    slightly_worse = write_run(tmp_path, degraded(forecasting__pred__minFDE=1.65), "b")
    assert main(["regress", "--baseline", str(baseline), "--run", str(slightly_worse)]) == 1
    assert main(["regress", "--baseline", str(baseline), "--run", str(slightly_worse), "--tolerance", "2"]) == 0


def test_update_keeps_tolerances_of_an_existing_baseline(tmp_path, baseline):
    data = json.loads(baseline.read_text())
    data["metrics"]["forecasting.pred.minFDE"]["abs_tol"] = 0.5
    baseline.write_text(json.dumps(data))
    run = write_run(tmp_path, degraded(forecasting__pred__minFDE=1.7), "newer")
    assert main(["regress", "--baseline", str(baseline), "--run", str(run), "--update"]) == 0
    entry = read_baseline(baseline)["forecasting.pred.minFDE"]
    assert entry["value"] == 1.7 and entry["abs_tol"] == 0.5


def test_a_run_on_other_test_scenes_is_flagged_but_not_failed(tmp_path, capsys):
    baseline = tmp_path / "baseline.json"
    recorded = {**RUN, "run": {"test_data": "aaaa"}}
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, recorded, "a")),
                 "--update"]) == 0
    assert json.loads(baseline.read_text())["test_data"] == "aaaa"
    capsys.readouterr()
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, recorded, "b"))]) == 0
    assert "not the baseline's" not in capsys.readouterr().out
    other = {**RUN, "run": {"test_data": "bbbb"}}
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, other, "c"))]) == 0
    out = capsys.readouterr().out
    assert "(fingerprint bbbb) is not the baseline's (aaaa)" in out and out.rstrip().endswith("within tolerance")


def test_a_folder_of_baselines_compares_each_run_with_its_own_test_split(tmp_path, capsys):
    folder = tmp_path / "baselines"
    folder.mkdir()
    on_a = {**RUN, "run": {"test_data": "aaaa"}}
    assert main(["regress", "--baseline", str(folder), "--run", str(write_run(tmp_path, on_a, "a")), "--update"]) == 0
    assert json.loads((folder / "aaaa.json").read_text())["test_data"] == "aaaa"
    data = json.loads((folder / "aaaa.json").read_text())
    data["metrics"]["forecasting.pred.minFDE"]["abs_tol"] = 0.5
    (folder / "aaaa.json").write_text(json.dumps(data))
    # Another machine's scenes: no baseline for them is a clear error, not a comparison with another split.
    on_b = {**degraded(forecasting__pred__minFDE=1.9), "run": {"test_data": "bbbb"}}
    run_b = write_run(tmp_path, on_b, "b")
    capsys.readouterr()
    assert main(["regress", "--baseline", str(folder), "--run", str(run_b)]) == 2
    assert "no baseline for this run's test split bbbb (it has aaaa)" in capsys.readouterr().err
    # --update adds that split's file, with the tracked metrics and tolerances of the one there.
    assert main(["regress", "--baseline", str(folder), "--run", str(run_b), "--update"]) == 0
    written = read_baseline(folder / "bbbb.json")["forecasting.pred.minFDE"]
    assert written["value"] == 1.9 and written["abs_tol"] == 0.5
    worse_on_a = {**degraded(forecasting__pred__minFDE=2.2), "run": {"test_data": "aaaa"}}
    assert main(["regress", "--baseline", str(folder), "--run", str(write_run(tmp_path, worse_on_a, "c"))]) == 1
    assert main(["regress", "--baseline", str(folder), "--run", str(run_b)]) == 0
    with pytest.raises(pytest.fail.Exception, match="forecasting.pred.minFDE"):
        check_regression(tmp_path / "c", folder)
    assert main(["regress", "--baseline", str(folder), "--run", str(write_run(tmp_path, RUN, "no-fingerprint"))]) == 2
    assert "records no test split fingerprint" in capsys.readouterr().err


def test_bad_baselines_are_refused(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"schema_version": 1, "metrics": {"x": {"value": 1, "better": "up"}}}))
    with pytest.raises(BaselineError, match="better"):
        read_baseline(path)
    assert main(["regress", "--baseline", str(tmp_path / "none.json"), "--run", str(tmp_path)]) == 2
    assert "no such" in capsys.readouterr().err
    with pytest.raises(BaselineError, match="nothing to write"):
        new_baseline({"unrelated.value": 1.0})


def test_update_from_a_run_that_lacks_tracked_metrics_is_refused(tmp_path, baseline, capsys):
    """An ``evaluate`` run (map AP only) must not shrink a benchmark's baseline to its few metrics."""
    before = baseline.read_text()
    partial = write_run(tmp_path, {"schema_version": 1, "map": RUN["map"]}, "map-only")
    assert main(["regress", "--baseline", str(baseline), "--run", str(partial), "--update"]) == 2
    assert "lacks 4 of the baseline's 5 tracked metrics" in capsys.readouterr().err
    assert baseline.read_text() == before


def test_metrics_and_baselines_that_are_not_json_objects_are_refused(tmp_path, baseline, capsys):
    listed = tmp_path / "listed"
    listed.mkdir()
    (listed / "metrics.json").write_text("[1]")
    assert main(["regress", "--baseline", str(baseline), "--run", str(listed)]) == 2
    assert "expected a JSON object of metrics, got list" in capsys.readouterr().err
    baseline.write_text("[]")
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, RUN, "good"))]) == 2
    assert "expected a JSON object, got list" in capsys.readouterr().err


def test_pytest_fixture_fails_on_regression(tmp_path, baseline):
    good = write_run(tmp_path, degraded(), "good")
    assert all(row.status == "ok" for row in check_regression(good, baseline))
    bad = write_run(tmp_path, degraded(forecasting__none__MR=0.5), "bad")
    with pytest.raises(pytest.fail.Exception, match="forecasting.none.MR"):
        check_regression(bad, baseline)


def test_plugin_is_registered_and_fixture_available(vmnbench_regression):
    assert vmnbench_regression is check_regression
    assert "eval.pytest_plugin" in {ep.value for ep in entry_points(group="pytest11")}


def test_compare_direction():
    rows = compare({"m": {"value": 1.0, "better": "lower", "abs_tol": 0.1}}, {"m": 0.5})
    assert rows[0].status == "improved"


def _with_entry(baseline, name, **fields):
    data = json.loads(baseline.read_text())
    data["metrics"][name].update(fields)
    baseline.write_text(json.dumps(data))


@pytest.mark.parametrize("name, fields, problem", [
    ("forecasting.pred.minFDE", {"value": float("nan")}, "value: must be a finite number, got nan"),
    ("forecasting.pred.minFDE", {"abs_tol": float("nan")}, "abs_tol: must be a finite number >= 0, got nan"),
    ("forecasting.pred.minFDE", {"rel_tol": "0.03"}, "rel_tol: must be a finite number >= 0, got '0.03'"),
    ("forecasting.pred.minFDE", {"abs_tol": -0.1}, "abs_tol: must be a finite number >= 0, got -0.1"),
    ("forecasting.pred.minFDE", {"value": -1.0}, "value: must be >= 0 (a distance), got -1.0"),
    ("forecasting.pred.minFDE", {"value": "1.6"}, "value: must be a finite number, got '1.6'"),
    ("map.chamfer.mAP", {"value": 50.5}, "value: must be in [0, 1] (a fraction), got 50.5"),
    ("map.chamfer.mAP", {"value": True}, "value: must be a finite number, got True"),
    ("forecasting.pred.minFDE", {"abs_tol": 10 ** 400}, "abs_tol: must be a finite number >= 0, got 1000"),
])
def test_a_baseline_the_gate_cannot_judge_is_bad_input(tmp_path, baseline, capsys, name, fields, problem):
    """NaN passed as "ok" and a string tolerance crashed with exit 1, the status of a regression."""
    _with_entry(baseline, name, **fields)
    run = write_run(tmp_path, RUN, "candidate")
    capsys.readouterr()
    assert main(["regress", "--baseline", str(baseline), "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{baseline}: metrics.{name}.{problem}" in err
    with pytest.raises(BaselineError, match="metrics." + name.replace(".", r"\.")):
        check_regression(run, baseline)


def test_a_baseline_entry_that_is_a_bare_number_is_bad_input(tmp_path, baseline, capsys):
    data = json.loads(baseline.read_text())
    data["metrics"]["forecasting.pred.minFDE"] = 1.6
    baseline.write_text(json.dumps(data))
    capsys.readouterr()
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, RUN, "candidate"))]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert (f"{baseline}: metrics.forecasting.pred.minFDE: expected an object with value, better and "
            "tolerances, got 1.6") in err


@pytest.mark.parametrize("changes, problem", [
    ({"forecasting__pred__minFDE": float("inf")}, "forecasting.pred.minFDE: must be a finite number, got inf"),
    ({"forecasting__pred__minFDE": float("-inf")}, "forecasting.pred.minFDE: must be a finite number, got -inf"),
    ({"forecasting__pred__minFDE": float("nan")}, "forecasting.pred.minFDE: must be a finite number, got nan"),
    ({"forecasting__pred__minFDE": -0.5}, "forecasting.pred.minFDE: must be >= 0 (a distance), got -0.5"),
    ({"map__chamfer__mAP": 50.5}, "map.chamfer.mAP: must be in [0, 1] (a fraction), got 50.5"),
    ({"forecasting__none__MR": 1.5}, "forecasting.none.MR: must be in [0, 1] (a fraction), got 1.5"),
    ({"forecasting__pred__minFDE": 10 ** 400}, "forecasting.pred.minFDE: must be a finite number, got inf"),
])
def test_a_run_value_the_gate_cannot_judge_is_bad_input(tmp_path, baseline, capsys, changes, problem):
    """These passed as "improved" (or, for NaN, failed as a regression)."""
    run = write_run(tmp_path, degraded(**changes), "candidate")
    capsys.readouterr()
    assert main(["regress", "--baseline", str(baseline), "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{run / 'metrics.json'}: {problem}" in err
    assert main(["regress", "--baseline", str(baseline), "--run", str(run), "--update"]) == 2
    assert problem in capsys.readouterr().err
    with pytest.raises(BaselineError, match=problem.split(":")[0].replace(".", r"\.")):
        check_regression(run, baseline)


def test_a_first_baseline_is_not_written_from_values_the_gate_cannot_judge(tmp_path, capsys):
    path = tmp_path / "new.json"
    run = write_run(tmp_path, degraded(map__chamfer__mAP=40.0))
    assert main(["regress", "--baseline", str(path), "--run", str(run), "--update"]) == 2
    assert "map.chamfer.mAP: must be in [0, 1] (a fraction), got 40.0" in capsys.readouterr().err
    assert not path.exists()


def test_untracked_values_outside_any_range_do_not_stop_the_gate(tmp_path, baseline):
    """Only the metrics the gate compares must be judgeable: a run records much else."""
    run = degraded()
    run["gap_closure"] = {"minFDE": float("nan")}
    run["map"]["chamfer"]["per_class"]["divider"]["AP"] = float("nan")
    assert main(["regress", "--baseline", str(baseline), "--run", str(write_run(tmp_path, run, "c"))]) == 0


def test_an_infinite_tolerance_scale_is_refused(tmp_path, baseline, capsys):
    run = write_run(tmp_path, RUN, "candidate")
    assert main(["regress", "--baseline", str(baseline), "--run", str(run), "--tolerance", "inf"]) == 2
    assert "--tolerance: must be a finite number >= 0, got inf" in capsys.readouterr().err


def test_a_run_section_that_is_not_an_object_records_no_fingerprint(tmp_path, capsys):
    folder = tmp_path / "baselines"
    folder.mkdir()
    run = write_run(tmp_path, {**RUN, "run": ["aaaa"]})
    assert main(["regress", "--baseline", str(folder), "--run", str(run)]) == 2
    assert "records no test split fingerprint" in capsys.readouterr().err
