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

FLICKER = {"perturbation": "lateral_shift", "strength": 1.0, "coherent": "lateral_shift@1",
           "flickering": "lateral_shift@1 flickering", "episodes": 12,
           "paired": {"score": {"mean_diff": -0.12, "ci95": [-0.2, -0.04], "p_value": 0.01},
                      "comfort": {"mean_diff": 0.0, "ci95": [0.0, 0.0], "p_value": 1.0},
                      "progress": {"mean_diff": -0.01, "ci95": [-0.03, 0.01], "p_value": 0.4}},
           "consistency": {"coherent": {"persistence": 0.99}, "flickering": {"persistence": 0.55}}}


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


def test_the_closed_loop_table_shows_comfort_and_map_consistency_and_the_flicker_pair():
    metrics = {**METRICS, "closed_loop": {**METRICS["closed_loop"],
                                          "lateral_shift@1": {"episodes": 12, "score": 0.7, "comfort": 0.5,
                                                              "consistency": {"persistence": 0.99,
                                                                              "displacement": 0.03}}},
               "closed_loop_flicker": FLICKER}
    text = render_report(metrics)
    assert "| lateral_shift@1 | 12 | 0.700 | - | - | - | - | 0.500 | 99.0 | 0.03 |" in text
    assert "| none | 50 | 0.500 | 0 | - | - | - | - | - | - |" in text
    for fragment in ["Coherent against flickering maps (lateral_shift at 1)", "same 12 episodes",
                     "| score | -0.120 | [-0.200, -0.040] | 0.010 |",
                     "Map persistence 99.0% coherent, 55.0% flickering",
                     "Flicker alone lowers the closed-loop score"]:
        assert fragment in text, fragment
    still = {**FLICKER, "paired": {**FLICKER["paired"], "score": {"mean_diff": -0.01, "ci95": [-0.05, 0.03],
                                                                   "p_value": 0.6}}}
    assert "Flicker alone does not measurably move the closed-loop score" in \
        render_report({**metrics, "closed_loop_flicker": still})


def test_the_protocol_sentence_names_how_the_forecasters_derive_lane_centres():
    from eval.report import protocol_sentence

    protocol = {"name": "paper", "classes": ["ped_crossing", "divider", "boundary"]}
    plain = protocol_sentence({"protocol": {**protocol, "lane_centres": "none"}})
    assert plain.startswith("Class protocol `paper`") and "lane centres" not in plain
    derived = protocol_sentence({"protocol": {**protocol, "lane_centres": "derived"}})
    assert "derive from each map's own dividers and boundaries (" in derived
    connected = protocol_sentence({"protocol": {**protocol, "lane_centres": "derived_connected"}})
    assert "boundaries and join through junctions" in connected and '"derived_connected"' in connected
    assert protocol_sentence({}) is None
