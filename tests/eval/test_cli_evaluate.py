import json
import subprocess
import sys
from pathlib import Path

import pytest

from eval.cli import main
from vmn.io import read_maps, write_maps
from vmn.metrics import map_ap
from vmn.types import MapElement, VectorMap

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_evaluate_the_shipped_example(tmp_path, capsys):
    assert main(["evaluate", "--pred", str(EXAMPLES / "pred.jsonl"), "--gt", str(EXAMPLES / "gt.jsonl"),
                 "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["schema_version"] == 1
    expected = map_ap(read_maps(EXAMPLES / "pred.jsonl"), read_maps(EXAMPLES / "gt.jsonl"), "frechet")
    assert metrics["map"]["frechet"]["mAP"] == pytest.approx(expected["mAP"])
    chamfer = metrics["map"]["chamfer"]
    assert chamfer["thresholds"] == [0.5, 1.0, 1.5]
    assert set(chamfer["per_class"]) == {"ped_crossing", "divider", "boundary"}
    assert set(chamfer["per_class"]["divider"]) >= {"0.5", "1.0", "1.5", "AP"}
    printed = capsys.readouterr().out
    assert f"{100 * chamfer['mAP']:.1f}" in printed  # the table shows percent


def test_metric_and_threshold_options(tmp_path):
    assert main(["evaluate", "--pred", str(EXAMPLES / "pred.jsonl"), "--gt", str(EXAMPLES / "gt.jsonl"),
                 "--out", str(tmp_path), "--metric", "chamfer", "--thresholds", "0.2,2"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert list(metrics["map"]) == ["chamfer"]
    assert set(metrics["map"]["chamfer"]["per_class"]["divider"]) >= {"0.2", "2.0"}


def test_by_range_scores_near_and_far_apart(tmp_path, capsys):
    from vmn.range_ap import map_ap_by_range

    args = ["evaluate", "--pred", str(EXAMPLES / "pred.jsonl"), "--gt", str(EXAMPLES / "gt.jsonl"),
            "--thresholds", "0.5,1.0"]
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    assert main(args + ["--out", str(tmp_path / "bands"), "--by-range"]) == 0
    plain, banded = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("plain", "bands"))
    assert "map_by_range" not in plain and banded["map"] == plain["map"]   # the whole split is scored as before
    expected = map_ap_by_range(read_maps(EXAMPLES / "pred.jsonl"), read_maps(EXAMPLES / "gt.jsonl"),
                               ("chamfer", "frechet"), thresholds=(0.5, 1.0))
    assert banded["map_by_range"] == json.loads(json.dumps(expected))
    assert "map AP by range (%)" in capsys.readouterr().out


def write(path, maps):
    write_maps(path, maps)
    return str(path)


@pytest.mark.parametrize("case", ["unmatched", "empty", "malformed", "missing"])
def test_bad_input_gives_a_one_line_error(tmp_path, capsys, case):
    gt = write(tmp_path / "gt.jsonl", [VectorMap("s/0", [MapElement("divider", [[0, 0], [1, 0]])])])
    pred = tmp_path / "pred.jsonl"
    if case == "unmatched":
        write(pred, [VectorMap("s/1", [])])
    elif case == "empty":
        pred.write_text("")
    elif case == "malformed":
        pred.write_text('{"schema_version": 1, "frame_id": "s/0", "elements": [{"label": "divider", '
                        '"points": [[0, 0]]}]}\n')
    assert main(["evaluate", "--pred", str(pred), "--gt", gt, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vmnbench evaluate: error:") and "\n" not in err
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.slow
def test_console_script_help():
    result = subprocess.run([sys.executable, "-m", "eval.cli", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "evaluate" in result.stdout
    result = subprocess.run([sys.executable, "-m", "eval.cli", "evaluate", "--help"], capture_output=True, text=True)
    assert "--thresholds" in result.stdout and "--set" in result.stdout


def test_unknown_config_key_is_reported(tmp_path, capsys):
    from dataclasses import dataclass

    from vmn.config import ConfigError, from_dict

    @dataclass
    class Section:
        epochs: int = 1
        lr: float = 1e-3

    assert from_dict(Section, {"lr": 1}, "train") == Section(1, 1.0)
    with pytest.raises(ConfigError, match=r"\[train\] unknown key 'epoch'"):
        from_dict(Section, {"epoch": 3}, "train")
    with pytest.raises(ConfigError, match="train.epochs: expected int"):
        from_dict(Section, {"epochs": "3"}, "train")
    bad = tmp_path / "bad.toml"
    bad.write_text("[x\n")
    assert main(["evaluate", "--config", str(bad), "--pred", "p", "--gt", "g", "--out", str(tmp_path)]) == 2
    assert "invalid TOML" in capsys.readouterr().err
    # a misspelled table is refused by every command, not only by those that read its real name
    for argv in (["--config", "configs/quick.toml", "--set", "map_trian.epochs=3"], ["--set", "nosuch=3"]):
        assert main(["evaluate", *argv, "--pred", "p", "--gt", "g", "--out", str(tmp_path)]) == 2
        assert "not a config table (a typo?)" in capsys.readouterr().err
    bad.write_bytes(b"\xff\xfe[data]\n")
    assert main(["evaluate", "--config", str(bad), "--pred", "p", "--gt", "g", "--out", str(tmp_path)]) == 2
    assert "not a UTF-8 text file" in capsys.readouterr().err


@pytest.mark.slow
def test_gt_may_be_a_dataset_folder_and_its_split(tmp_path, capsys):
    from sim.dataset import generate_dataset, quick_config
    from vmn.datasets import open_dataset

    root = tmp_path / "data"
    generate_dataset(quick_config(), root, seed=0)
    truth = [frame.gt_map for frame in open_dataset(root, "train", sensors=False)]
    # Predictions: the train split's true maps without their dividers, so divider AP is 0.
    pred = write(tmp_path / "pred.jsonl", [VectorMap(m.frame_id, [e for e in m.elements if e.label != "divider"],
                                                     m.window) for m in truth])
    assert main(["evaluate", "--pred", pred, "--gt", str(root), "--split", "train",
                 "--out", str(tmp_path / "out")]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    expected = map_ap(read_maps(pred), truth, "chamfer")
    assert metrics["map"]["chamfer"]["mAP"] == pytest.approx(expected["mAP"])
    assert metrics["map"]["chamfer"]["per_class"]["divider"]["AP"] == 0.0
    assert metrics["map"]["chamfer"]["per_class"]["boundary"]["AP"] == pytest.approx(1.0)
    # The test split (the default) has other frame ids: the same predictions match nothing there.
    assert main(["evaluate", "--pred", pred, "--gt", str(root), "--out", str(tmp_path / "out2")]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["predict-map", "--checkpoint", "m.pt", "--data", "d", "--out", "p.jsonl", "--batch-size", "0"],
    ["predict-map", "--checkpoint", "m.pt", "--data", "d", "--out", "p.jsonl", "--threads", "-1"],
    ["train-map", "--data", "d", "--out", "o", "--threads", "0"],
    ["closed-loop", "--out", "o", "--workers", "0"],
    ["run", "--out", "o", "--workers", "-2"],
    ["generate", "--out", "o", "--workers", "two"],
])
def test_counts_below_one_are_refused_before_any_work(argv, capsys):
    with pytest.raises(SystemExit) as exit_status:   # argparse's usage error, status 2
        main(argv)
    assert exit_status.value.code == 2
    err = capsys.readouterr().err
    assert "expected at least 1" in err or "expected an integer, got 'two'" in err


@pytest.mark.slow
def test_consistency_option_scores_the_maps_over_consecutive_frames(tmp_path, capsys):
    from sim.dataset import generate_dataset, quick_config
    from vmn.consistency import temporal_consistency
    from vmn.datasets import open_dataset

    root = tmp_path / "data"
    generate_dataset(quick_config(), root, seed=0)
    frames = list(open_dataset(root, "train", sensors=False))
    truth = [frame.gt_map for frame in frames]
    # Predictions: the true maps shifted sideways by 0.3 m in alternate frames (0.3 m flicker).
    shifted = [VectorMap(m.frame_id, [MapElement(e.label, e.points + [0.0, 0.3 * (k % 2)]) for e in m.elements],
                         m.window) for k, m in enumerate(truth)]
    pred = write(tmp_path / "pred.jsonl", shifted)
    base = ["evaluate", "--pred", pred, "--gt", str(root), "--split", "train"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    plain = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    assert "consistency" not in plain and "temporal consistency" not in capsys.readouterr().out
    assert main(base + ["--out", str(tmp_path / "out"), "--consistency"]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["map"] == plain["map"]   # map AP as without the option
    consistency = metrics["consistency"]
    expected = temporal_consistency(shifted, {f.frame_id: f.ego_pose for f in frames}, truth)
    assert consistency["persistence"] == pytest.approx(expected["persistence"])
    assert consistency["C-mAP"] == pytest.approx(expected["C-mAP"])
    assert consistency["mAP"] == pytest.approx(metrics["map"]["chamfer"]["mAP"])
    assert consistency["num_scenes"] == 2 and consistency["num_pairs"] == len(frames) - 2
    assert set(consistency["per_class"]) == {"ped_crossing", "divider", "boundary"}
    assert set(consistency["per_class"]["divider"]) >= {"persistence", "displacement", "AP", "C-AP", "by_threshold"}
    # The flicker shows: the truth itself barely moves, the prediction moves by about 0.3 m.
    assert consistency["ground_truth"]["displacement"] < 0.05
    assert 0.2 < consistency["displacement"] < 0.4
    assert "temporal consistency" in capsys.readouterr().out
    assert main(base + ["--out", str(tmp_path / "strict"), "--consistency", "--consistency-threshold", "0.1"]) == 0
    strict = json.loads((tmp_path / "strict" / "metrics.json").read_text())["consistency"]
    assert strict["threshold"] == 0.1 and strict["persistence"] < consistency["persistence"]


def test_consistency_needs_a_dataset_for_the_poses(tmp_path, capsys):
    assert main(["evaluate", "--pred", str(EXAMPLES / "pred.jsonl"), "--gt", str(EXAMPLES / "gt.jsonl"),
                 "--out", str(tmp_path), "--consistency"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--consistency needs the frames' ego poses" in err and "\n" not in err
    assert not (tmp_path / "metrics.json").exists()
    with pytest.raises(SystemExit):
        main(["evaluate", "--pred", "p", "--gt", "g", "--out", str(tmp_path), "--consistency-threshold", "0"])


# --- Large prediction files (issue 31, part 6): streamed, scored as before, in time linear in size ---

def many_frames(num_frames, per_class=12, seed=0):
    """Frames of lines and crossings: noisy copies (some reversed) and false positives."""
    import numpy as np

    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for f in range(num_frames):
        gt, pred = [], []
        for label in ("divider", "boundary", "ped_crossing"):
            for _ in range(3):
                line = rng.uniform([-25, -12], [10, 12]) + np.cumsum(rng.uniform([1, -1], [4, 1], (5, 2)), axis=0)
                if label == "ped_crossing":
                    line[-1] = line[0]
                gt.append(MapElement(label, line))
            for k in range(per_class):
                points = gt[-1 - k % 3].points + rng.normal(0, rng.choice([0.1, 0.5, 1.0]), (5, 2))
                if label == "ped_crossing":
                    points[-1] = points[0]
                elif k % 2:
                    points = points[::-1]
                pred.append(MapElement(label, points, score=round(float(rng.random()), 2)))
        gts.append(VectorMap(f"big/{f:05d}", gt))
        preds.append(VectorMap(f"big/{f:05d}", pred))
    return preds, gts


@pytest.mark.slow
def test_a_file_of_many_frames_is_streamed_and_scores_as_map_ap(tmp_path, capsys):
    preds, gts = many_frames(60)
    shards = [write(tmp_path / "pred-a.jsonl", preds[::2]), write(tmp_path / "pred-b.jsonl", preds[1::2])]
    gt = write(tmp_path / "gt.jsonl", gts)
    assert main(["evaluate", "--pred", *shards, "--gt", gt, "--out", str(tmp_path / "out")]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    for metric in ("chamfer", "frechet"):
        expected = json.loads(json.dumps(map_ap(preds, gts, metric)))
        assert metrics["map"][metric] == expected
    assert capsys.readouterr().err == ""   # no progress bars where stderr is not a terminal


def test_frames_missing_from_a_streamed_file_are_counted_in_one_line(tmp_path, capsys):
    preds, gts = many_frames(4, per_class=1)
    pred = write(tmp_path / "pred.jsonl", [preds[0], preds[2], VectorMap("big/99999", [])])
    gt = write(tmp_path / "gt.jsonl", gts)
    assert main(["evaluate", "--pred", pred, "--gt", gt, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.endswith("frame ids do not match: 2 ground-truth frames without prediction, "
                                            "1 predicted frames without ground truth (no prediction for frame "
                                            "'big/00001')")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.slow
def test_evaluate_time_grows_as_the_file(tmp_path, capsys):
    """``evaluate`` on a file of 4N elements takes under 6 times what it takes on N elements
    (a quadratic step would make it 16): the least of two runs each, against noise."""
    import time

    times = {}
    for frames in (30, 120):
        preds, gts = many_frames(frames, seed=frames)
        pred, gt = write(tmp_path / f"pred{frames}.jsonl", preds), write(tmp_path / f"gt{frames}.jsonl", gts)
        runs = []
        for _ in range(2):
            start = time.perf_counter()
            assert main(["evaluate", "--pred", pred, "--gt", gt, "--out", str(tmp_path / f"out{frames}")]) == 0
            runs.append(time.perf_counter() - start)
        times[frames] = min(runs)
    capsys.readouterr()
    assert times[120] < 6 * times[30], times
