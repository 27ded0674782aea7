import json

from eval.cli import main
from eval.report import render_report

METRICS = {
    "schema_version": 1,
    "run": {"config_path": "configs/quick.toml", "seed": 0, "git_commit": "abc123", "vmnbench_version": "0.1.0"},
    "map": {"chamfer": {"per_class": {"ped_crossing": {"AP": 0.5}, "divider": {"AP": 0.25},
                                      "boundary": {"AP": None}}, "mAP": 0.375, "thresholds": [0.5, 1.0, 1.5]}},
    "forecasting": {
        "none": {"minADE": 1.2, "minFDE": 2.5, "MR": 0.4, "num_samples": 321, "ci95": {"minFDE": [2.4, 2.6]}},
        "gt": {"minADE": 1.0, "minFDE": 2.0, "MR": 0.3, "num_samples": 321},
        "pred": {"minADE": 1.1, "minFDE": 2.2, "MR": 0.35, "num_samples": 321},
    },
    "gap_closure": {"minADE": 0.5, "minFDE": 0.6, "MR": 0.5},
    "paired": {"pred_vs_none": {"minFDE": {"mean_diff": -0.3, "ci95": [-0.4, -0.2], "p_value": 0.0004}}},
    "sensitivity": {"spearman_map_vs_minFDE": -0.95,
                    "curves": {"lateral_shift": [{"strength": 0.5, "mAP": 0.6, "minFDE": 2.1, "MR": 0.3}]}},
    "closed_loop": {"none": {"episodes": 50, "score": 0.5, "at_fault_collisions": 0},
                    "gt": {"episodes": 50, "score": 0.9, "at_fault_collisions": 0}},
    "closed_loop_sensitivity": {"perturbation": "lateral_shift", "spearman_map_vs_score": 1.0,
                                "points": [{"setting": "gt", "strength": 0.0, "mAP": 1.0, "score": 0.9},
                                           {"setting": "lateral_shift@1", "strength": 1.0, "mAP": 0.72,
                                            "score": 0.7}]},
    "timings": {"generate": 12.5},
}


def test_report_shows_every_section_in_percent():
    text = render_report(METRICS)
    for fragment in ["## Map quality", "| 50.0 | 25.0 | - | 37.5 |", "trajectories only", "2.500 [2.400, 2.600]",
                     "40.000", "Gap closure", "minFDE 0.60 (paper 0.53)", "pred vs none", "< 0.001",
                     "Spearman correlation between map mAP and minFDE over all perturbations: -0.950",
                     "| lateral_shift | 0.5 | 60.0 |", "## Closed loop", "| generate | 12.5 |", "abc123",
                     "| lateral_shift@1 | 72.0 | 0.700 |",
                     "Spearman correlation between map mAP and closed-loop score: 1.000"]:
        assert fragment in text, fragment
    assert text.index("| gt | 50") < text.index("| none | 50"), "closed-loop settings ordered by score"


def test_sections_without_metrics_are_left_out():
    text = render_report({"schema_version": 1, "map": METRICS["map"]})
    assert "## Map quality" in text and "forecasting" not in text.lower()


def test_report_command(tmp_path, capsys):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "bev.png").write_bytes(b"\x89PNG")
    (tmp_path / "metrics.json").write_text(json.dumps(METRICS))
    assert main(["report", "--run", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    assert "![bev](figures/bev.png)" in report
    assert main(["report", "--run", str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err
    for text, message in [("{}", "not a vmnbench metrics file"), ("[1]", "not a vmnbench metrics file"),
                          (json.dumps({"map": {"chamfer": {"mAP": "high"}}}), "does not follow the metrics schema")]:
        (tmp_path / "metrics.json").write_text(text)
        assert main(["report", "--run", str(tmp_path)]) == 2
        assert message in capsys.readouterr().err
