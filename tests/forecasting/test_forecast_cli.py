import json

import pytest

from eval.cli import main
from forecasting.frames_io import read_frames, write_frames
from forecasting.synthetic import make_frames

QUICK = ["--set", "forecast_train.epochs=1", "--set", "forecast_train.num_threads=1",
         "--set", "forecast_model.d_model=32", "--set", "forecast_model.feedforward=64",
         "--set", "forecast_model.motion_layers=1", "--set", "forecast_model.map_layers=1",
         "--set", "forecast_model.num_regions=3", "--set", "forecast_model.proposals_per_region=2",
         "--set", "forecast_model.num_modes=3", "--set", "forecast_data.max_neighbors=3"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    for split, seed in (("train", 1), ("val", 2), ("test", 3)):
        write_frames(root / split / "frames.jsonl", make_frames(1, seed, split))
    return root


def test_frames_round_trip(dataset):
    frames = read_frames(dataset / "train" / "frames.jsonl")
    again = make_frames(1, 1, "train")
    assert [f.frame_id for f in frames] == [f.frame_id for f in again]
    assert frames[3].gt_map.elements == again[3].gt_map.elements
    assert (frames[3].agents[2].x == again[3].agents[2].x).all()


@pytest.mark.slow
def test_train_forecast_gt_then_perturbed(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-forecast", "--map-source", "gt", "--data", str(dataset), "--out", str(out),
                 "--no-progress", *QUICK]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["forecasting"]) == {"gt", "cv", "ctrv"}
    assert metrics["forecasting"]["gt"]["ci95"]["minFDE"][0] <= metrics["forecasting"]["gt"]["minFDE"]
    assert (out / "run.json").is_file() and (out / "forecasts-test.jsonl").is_file()
    assert "minFDE" in capsys.readouterr().out
    # Train on GT, score on a perturbed GT: the robustness setting.
    cross = tmp_path / "cross"
    assert main(["train-forecast", "--map-source", "gt", "--eval-map-source", "perturbed",
                 "--perturbation", "lateral_shift", "--strength", "2.0", "--data", str(dataset),
                 "--out", str(cross), "--no-progress", *QUICK]) == 0
    metrics = json.loads((cross / "metrics.json").read_text())
    assert metrics["eval_map_source"] == "perturbed"
    assert metrics["perturbation"] == {"name": "lateral_shift", "strength": 2.0}
    # Train on perturbed maps, starting from the GT-map model's weights.
    warm = tmp_path / "warm"
    assert main(["train-forecast", "--map-source", "perturbed", "--perturbation", "vertex_jitter",
                 "--init-from", str(out / "model.pt"), "--data", str(dataset), "--out", str(warm),
                 "--no-progress", *QUICK]) == 0
    assert json.loads((warm / "metrics.json").read_text())["init_from"] == str(out / "model.pt")


@pytest.mark.slow
def test_extra_data_joins_the_training_scenes_only(dataset, tmp_path, capsys):
    extra = tmp_path / "extra"
    write_frames(extra / "train" / "frames.jsonl", make_frames(2, 4, "train"))
    assert main(["train-forecast", "--map-source", "none", "--data", str(dataset), "--out", str(tmp_path / "a"),
                 "--no-progress", *QUICK]) == 0
    alone = capsys.readouterr().out
    assert main(["train-forecast", "--map-source", "none", "--data", str(dataset), "--extra-data", str(extra),
                 "--out", str(tmp_path / "b"), "--no-progress", *QUICK]) == 0
    joined = capsys.readouterr().out

    def counts(out):   # "samples: T train, V val, S test ..."
        line = next(line for line in out.splitlines() if line.startswith("samples:"))
        return [int(word) for word in line.replace(",", " ").split() if word.isdigit()]

    assert counts(joined)[0] > counts(alone)[0]
    assert counts(joined)[1:] == counts(alone)[1:]      # validation and test are DATA's
    empty = tmp_path / "empty"
    write_frames(empty / "train" / "frames.jsonl", [])
    assert main(["train-forecast", "--map-source", "none", "--data", str(dataset), "--extra-data", str(empty),
                 "--out", str(tmp_path / "c"), *QUICK]) == 2
    assert "the train split has no frames" in capsys.readouterr().err
    assert main(["train-forecast", "--map-source", "pred", "--pred-maps", str(tmp_path / "p.jsonl"),
                 "--data", str(dataset), "--extra-data", str(extra), "--out", str(tmp_path / "d")]) == 2
    assert "cover DATA's frames only" in capsys.readouterr().err


def test_bad_input_exits_2_with_one_line(dataset, tmp_path, capsys):
    cases = [
        (["--map-source", "pred"], "needs a predicted-map file"),
        (["--map-source", "none", "--eval-map-source", "gt"], "cannot be scored"),
        (["--map-source", "gt", "--set", "forecast_train.epoch=3"], "unknown key 'epoch'"),
        (["--map-source", "gt", "--init-from", str(tmp_path / "missing.pt")], "missing.pt"),
        # options of another map source would be silently ignored
        (["--map-source", "gt", "--pred-maps", str(tmp_path / "p.jsonl")], "--pred-maps goes with --map-source pred"),
        (["--map-source", "gt", "--strength", "2"], "--strength goes with --map-source perturbed"),
        (["--map-source", "perturbed", "--perturbation", "dropout", "--strength", "0"], "needs a strength above 0"),
    ]
    for extra, message in cases:
        code = main(["train-forecast", "--data", str(dataset), "--out", str(tmp_path / "x"), *extra])
        assert code == 2
        assert message in capsys.readouterr().err
    assert main(["train-forecast", "--map-source", "gt", "--data", str(tmp_path / "nowhere"),
                 "--out", str(tmp_path / "y")]) == 2
    assert "no such dataset folder" in capsys.readouterr().err


def test_config_tables_parse_and_default_equals_the_dataclasses():
    import tomllib
    from pathlib import Path

    from forecasting.model import ForecastModelConfig
    from forecasting.samples import ForecastDataConfig
    from forecasting.train import ForecastTrainConfig
    from vmn.config import from_dict

    root = Path(__file__).resolve().parents[2] / "configs"
    tables = {"forecast_model": ForecastModelConfig, "forecast_train": ForecastTrainConfig,
              "forecast_data": ForecastDataConfig}
    for preset in ("quick", "default", "paper"):
        config = tomllib.loads((root / f"{preset}.toml").read_text())
        built = {name: from_dict(cls, config[name], name) for name, cls in tables.items()}
        if preset == "default":
            # lane_centres defaults to what models did before the option (cards that predate it
            # must keep meaning that); the preset derives them.
            defaults = {name: cls() for name, cls in tables.items()}
            defaults["forecast_model"].lane_centres = "derived"
            # 2 epochs over its 432 scenes (benchmark.forecast_extra_scenes): the steps of 6 over 144
            defaults["forecast_train"].epochs = 2
            assert config["benchmark"]["forecast_extra_scenes"] == 288
            assert built == defaults


def test_train_forecast_with_predicted_maps(dataset, tmp_path):
    from vmn.io import write_maps
    from vmn.types import MapElement, VectorMap

    # Stand-in predictions: the GT elements with made-up confidences, for every frame of every split.
    maps = []
    for split in ("train", "val", "test"):
        for frame in read_frames(dataset / split / "frames.jsonl"):
            elements = [MapElement(e.label, e.points, 0.8, [0.5] * len(e.points)) for e in frame.gt_map.elements]
            maps.append(VectorMap(frame.frame_id, elements, frame.gt_map.window))
    write_maps(tmp_path / "pred.jsonl", maps)
    out = tmp_path / "run"
    assert main(["train-forecast", "--map-source", "pred", "--pred-maps", str(tmp_path / "pred.jsonl"),
                 "--data", str(dataset), "--out", str(out), "--no-progress", *QUICK]) == 0
    assert "pred" in json.loads((out / "metrics.json").read_text())["forecasting"]


def test_bad_frames_file_names_the_line(tmp_path):
    path = tmp_path / "frames.jsonl"
    write_frames(path, make_frames(1, 0)[:2])
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1].replace('"timestamp"', '"time"') + "\n")
    with pytest.raises(ValueError, match=r"frames.jsonl:2: timestamp: missing"):
        read_frames(path)
    path.write_text("{not json\n")
    with pytest.raises(ValueError, match=r"frames.jsonl:1: invalid JSON"):
        read_frames(path)


def _script(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_score_forecasters_rescores_what_train_forecast_reported(dataset, tmp_path, capsys):
    out, short = tmp_path / "run", tmp_path / "short"
    assert main(["train-forecast", "--map-source", "gt", "--data", str(dataset), "--out", str(out),
                 "--no-progress", *QUICK, "--set", "forecast_train.epochs=2"]) == 0
    assert main(["train-forecast", "--map-source", "gt", "--data", str(dataset), "--out", str(short),
                 "--no-progress", *QUICK]) == 0
    reported = json.loads((out / "metrics.json").read_text())["forecasting"]["gt"]["minFDE"]
    module = _script("score_forecasters")
    capsys.readouterr()
    assert module.main(["--data", str(dataset), str(out / "model.pt"), str(out / "checkpoint.pt"),
                        str(short / "model.pt"), "--paired"]) == 0
    lines = capsys.readouterr().out.splitlines()
    scored = [float(line.split("minFDE ")[1].split()[0]) for line in lines if "minFDE minus" not in line]
    # keep = "last" (the preset): model.pt is the last epoch, so both score alike, as train-forecast said.
    assert scored[:2] == [pytest.approx(reported, abs=5e-4)] * 2
    # Paired on the same agents: the same model twice differs by exactly 0; the 1-epoch model by
    # its minFDE minus the first one's (each printed to 3 decimals).
    paired = [line.split(": ", 1)[1] for line in lines if "minFDE minus" in line]
    assert paired[0] == "+0.000 [+0.000, +0.000], p = 1"
    assert float(paired[1].split()[0]) == pytest.approx(scored[2] - scored[0], abs=1.5e-3)
    assert scored[2] != scored[0]
    # --split train scores the training split's keyframe samples, the frames the model learnt from.
    from forecasting.frames_io import load_split
    from forecasting.map_sources import NoMap
    from forecasting.samples import extract_samples

    assert module.main(["--data", str(dataset), "--split", "train", str(out / "model.pt")]) == 0
    def agents(line: str) -> int:
        return int(line.split("(")[-1].split()[0])

    train_agents = agents(capsys.readouterr().out)
    assert train_agents == len(extract_samples(load_split(dataset, "train"), NoMap())) != agents(lines[0])


def test_window_reach_by_hand():
    import numpy as np

    from vmn.types import Window

    breakdown = _script("map_gain_breakdown")
    window = Window(-30.0, 30.0, -15.0, 15.0)
    reach = breakdown.window_reach
    assert reach(window, np.array([0.0, 0.0]), 0.0) == pytest.approx(30.0)          # centred, heading +x
    assert reach(window, np.array([25.0, 0.0]), 0.0) == pytest.approx(5.0)          # 5 m short of the front
    assert reach(window, np.array([0.0, 0.0]), np.pi / 2) == pytest.approx(15.0)    # heading across the box
    assert reach(window, np.array([40.0, 0.0]), 0.0) == 0.0                         # past the front edge


@pytest.mark.slow
def test_map_gain_breakdown_groups_cover_every_agent(dataset, tmp_path, capsys):
    runs = {}
    for source in ("none", "gt"):
        runs[source] = tmp_path / source
        assert main(["train-forecast", "--map-source", source, "--data", str(dataset), "--out", str(runs[source]),
                     "--no-progress", *QUICK]) == 0
    breakdown = _script("map_gain_breakdown")
    capsys.readouterr()
    assert breakdown.main(["--data", str(dataset), str(runs["none"] / "model.pt"), str(runs["gt"] / "model.pt")]) == 0
    lines = capsys.readouterr().out.splitlines()
    reported = json.loads((runs["gt"] / "metrics.json").read_text())["forecasting"]["gt"]["minFDE"]
    test_lines = lines[1:lines.index(next(line for line in lines if line.startswith("train")))]
    agents = {line.split("agents")[0].rsplit(None, 1)[0].strip(): int(line.split("agents")[0].split()[-1])
              for line in test_lines}
    assert agents["straight future"] + agents["curved future"] == agents["all"]
    assert sum(n for name, n in agents.items() if name.startswith("map reach")) == agents["all"]
    all_line = next(line for line in test_lines if line.strip().startswith("all"))
    assert float(all_line.split("map ")[-1].split()[0]) == pytest.approx(reported, abs=5e-4)
    with pytest.raises(SystemExit):
        breakdown.main(["--data", str(dataset), str(runs["gt"] / "model.pt"), str(runs["none"] / "model.pt")])
    capsys.readouterr()
    models = [str(runs["none"] / "model.pt"), str(runs["gt"] / "model.pt")]
    assert breakdown.main(["--data", str(dataset), "--split", "test", *models]) == 0
    assert not any(line.startswith("train") for line in capsys.readouterr().out.splitlines())
    with pytest.raises(SystemExit) as stopped:   # a split that is not there: one line, exit 2
        breakdown.main(["--data", str(tmp_path / "nowhere"), *models])
    assert stopped.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_lane_centre_coverage_counts_found_and_true_length_by_layout(tmp_path, capsys):
    import numpy as np

    from forecast_helpers import frame_with, straight_track, times
    from vmn.types import MapElement

    # A two-lane road whose true centres lie midway (found, 60 m each) and a third true centre
    # 10 m off the road, which no line bounds (missed): recall 2/3, precision 1.
    elements = [MapElement(label, [[-30.0, y], [30.0, y]])
                for label, y in (("boundary", -3.5), ("divider", 0.0), ("boundary", 3.5))]
    elements += [MapElement("centerline", [[-30.0, y], [30.0, y]]) for y in (-1.75, 1.75, 10.0)]
    frame = frame_with([straight_track("ego", 0, 0, 0, 10.0, times(), "ego")], elements=elements,
                       frame_id="scene-0007/000001")
    write_frames(tmp_path / "val" / "frames.jsonl", [frame])
    manifest = {"splits": {"val": [{"scene_id": "scene-0007", "layout": "proc_road"}]}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    assert _script("lane_centre_coverage").main(["--data", str(tmp_path), "--split", "val"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    assert set(rows) == {"proc_road", "all"}
    assert "true      180 m  recall  66.7%  precision 100.0%" in rows["all"]
    assert np.isclose(float(rows["proc_road"].split("recall")[1].split("%")[0]), 66.7)
