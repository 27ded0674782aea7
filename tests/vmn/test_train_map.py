"""VectorMapNet training: overfitting, determinism, resume, two stages, checkpoints, CLI, DDP."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_model_helpers import tiny_model_config, tiny_train_config  # noqa: E402
from vmn.model.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint  # noqa: E402
from vmn.model.predict import predict_frames  # noqa: E402
from vmn.model.synthetic import toy_frames  # noqa: E402
from vmn.model.train import epoch_batches, learning_rate, train  # noqa: E402

torch.set_num_threads(1)
QUIET = dict(progress=False, log=lambda line: None)


@pytest.fixture(scope="module")
def frames():
    return toy_frames(2, seed=0, n_ground=3000)


@pytest.fixture(scope="module")
def overfit_run(frames, tmp_path_factory):
    """A tiny LiDAR model trained on 2 frames for 100 epochs (~15 s)."""
    out = tmp_path_factory.mktemp("overfit")
    summary = train(tiny_model_config("lidar"), tiny_train_config(100), frames, [], out, seed=0, **QUIET)
    return out, summary


def _state(path):
    return torch.load(path, weights_only=True)["model"]


@pytest.mark.slow
def test_tiny_model_overfits_two_frames(frames, overfit_run):
    out, summary = overfit_run
    first, last = summary["history"][0]["train"], summary["history"][-1]["train"]
    assert last["loss"] < first["loss"] / 20
    assert last["gen"] < 0.5 and last["cls"] < 0.05
    model = load_model(out / "map.pt")
    predictions = predict_frames(model, frames)
    matched = total = 0
    for frame, prediction in zip(frames, predictions):
        for gt in frame.gt_map.elements:
            target = model.encoder.vertices(gt.points)
            errors = [np.abs(p.points - target).max() for p in prediction.elements
                      if p.label == gt.label and p.points.shape == target.shape]
            total += 1
            matched += bool(errors) and min(errors) <= 0.6     # within two 0.3 m cells
    assert matched >= total - 1, f"only {matched} of {total} GT polylines reproduced"
    from vmn.metrics import map_ap
    assert map_ap(predictions, [f.gt_map for f in frames], metric="chamfer")["mAP"] > 0.9


@pytest.mark.slow
def test_same_seed_same_weights_other_seed_different(frames, tmp_path):
    runs = {}
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        train(tiny_model_config("fusion"), tiny_train_config(2), frames, [], tmp_path / name, seed=seed, **QUIET)
        runs[name] = _state(tmp_path / name / "map.pt")
    assert all(torch.equal(runs["a"][k], runs["b"][k]) for k in runs["a"])
    assert not all(torch.equal(runs["a"][k], runs["c"][k]) for k in runs["a"])


@pytest.mark.slow
def test_resume_continues_exactly(frames, tmp_path):
    config, train_config = tiny_model_config("lidar"), tiny_train_config(4, finetune_epochs=1)
    train(config, train_config, frames, frames, tmp_path / "straight", seed=3, **QUIET)
    interrupted = train(config, train_config, frames, frames, tmp_path / "resumed", seed=3,
                        stop_after_epochs=2, **QUIET)
    assert len(interrupted["history"]) == 2
    assert load_checkpoint(tmp_path / "resumed" / "last.pt")["epoch"] == 2
    resumed = train(config, train_config, frames, frames, tmp_path / "resumed", seed=3, resume=True, **QUIET)
    assert [r["epoch"] for r in resumed["history"]] == [1, 2, 3, 4, 5]
    a, b = _state(tmp_path / "straight" / "map.pt"), _state(tmp_path / "resumed" / "map.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_with_another_config_is_refused(frames, tmp_path):
    train(tiny_model_config("lidar"), tiny_train_config(1), frames, [], tmp_path, **QUIET)
    with pytest.raises(ValueError, match=r"different \[map_train\] lr"):
        train(tiny_model_config("lidar"), tiny_train_config(2, lr=1e-4), frames, [], tmp_path, resume=True, **QUIET)
    with pytest.raises(ValueError, match=r"different \[map_model\]"):
        train(tiny_model_config("fusion"), tiny_train_config(2), frames, [], tmp_path, resume=True, **QUIET)


@pytest.mark.slow
def test_resume_with_a_shortened_schedule_equals_a_fresh_short_run(frames, tmp_path):
    """A long run cut short on resume (decay moved, but after the epochs done) is exactly the
    short run; moving the decay before the finished epochs is refused."""
    config = tiny_model_config("lidar")
    short = tiny_train_config(3, decay_epochs=(2,))
    train(config, short, frames, [], tmp_path / "short", seed=1, **QUIET)
    train(config, tiny_train_config(6, decay_epochs=(5,)), frames, [], tmp_path / "cut", seed=1,
          stop_after_epochs=2, **QUIET)
    with pytest.raises(ValueError, match="other learning rates"):
        train(config, tiny_train_config(3, decay_epochs=(1,)), frames, [], tmp_path / "cut", seed=1,
              resume=True, **QUIET)
    summary = train(config, short, frames, [], tmp_path / "cut", seed=1, resume=True, **QUIET)
    assert summary["complete"] and summary["schedule_changes"][0]["at_epoch"] == 2
    a, b = _state(tmp_path / "short" / "map.pt"), _state(tmp_path / "cut" / "map.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_init_from_is_a_recorded_warm_restart(frames, tmp_path):
    """--init-from starts from the given weights (not a fresh init), records where they came
    from, keeps that record across --resume, and refuses a model of another [map_model]."""
    config = tiny_model_config("lidar")
    train(config, tiny_train_config(1), frames, [], tmp_path / "first", seed=0, **QUIET)
    train(config, tiny_train_config(1), frames, [], tmp_path / "fresh", seed=0, **QUIET)
    train(config, tiny_train_config(2), frames, [], tmp_path / "warm", seed=0, stop_after_epochs=1,
          init_from=tmp_path / "first" / "map.pt", **QUIET)
    summary = train(config, tiny_train_config(2), frames, [], tmp_path / "warm", seed=0, resume=True, **QUIET)
    assert summary["complete"] and summary["init_from"]["checkpoint"] == str(tmp_path / "first" / "map.pt")
    assert len(summary["init_from"]["history"]) == 1 and len(summary["history"]) == 2
    card = json.loads((tmp_path / "warm" / "map.json").read_text())
    assert card["init_from"]["sha256"] == summary["init_from"]["sha256"]
    fresh, warm = _state(tmp_path / "fresh" / "map.pt"), _state(tmp_path / "warm" / "map.pt")
    assert not all(torch.equal(fresh[k], warm[k]) for k in fresh)
    lower = dataclasses.replace(config, detector=dataclasses.replace(config.detector, score_threshold=0.01))
    train(lower, tiny_train_config(1), frames, [], tmp_path / "lower", init_from=tmp_path / "first" / "map.pt",
          **QUIET)   # inference settings are not what a model learnt: a warm restart may change them
    finer = dataclasses.replace(config, generator=dataclasses.replace(config.generator, box_samples=12))
    train(finer, tiny_train_config(1), frames, [], tmp_path / "finer", init_from=tmp_path / "first" / "map.pt",
          **QUIET)   # nor is the generator's memory grid: no weight depends on it
    with pytest.raises(ValueError, match="same \\[map_model\\]"):
        train(tiny_model_config("camera"), tiny_train_config(1), frames, [], tmp_path / "other",
              init_from=tmp_path / "first" / "map.pt", **QUIET)
    wider = dataclasses.replace(config, generator=dataclasses.replace(config.generator, max_vertices=20))
    with pytest.raises(ValueError, match="same \\[map_model\\]"):
        train(wider, tiny_train_config(1), frames, [], tmp_path / "wider", init_from=tmp_path / "first" / "map.pt",
              **QUIET)


def test_second_stage_trains_only_the_generator(frames, tmp_path):
    train(tiny_model_config("lidar"), tiny_train_config(1), frames, [], tmp_path / "one", seed=0, **QUIET)
    summary = train(tiny_model_config("lidar"), tiny_train_config(1, finetune_epochs=2), frames, [],
                    tmp_path / "two", seed=0, **QUIET)
    assert [r["stage"] for r in summary["history"]] == [1, 2, 2]
    a, b = _state(tmp_path / "one" / "map.pt"), _state(tmp_path / "two" / "map.pt")
    frozen = [k for k in a if not k.startswith("generator.")]
    assert all(torch.equal(a[k], b[k]) for k in frozen)         # weights and BatchNorm statistics
    assert not all(torch.equal(a[k], b[k]) for k in a if k.startswith("generator."))


def test_the_keypoint_gate_chooses_predicted_or_true_keypoints_per_line(frames, overfit_run):
    """Stage 2 with ``finetune_keypoint_gate``: a huge gate keeps every prediction's keypoints (the
    paper's stage 2), a tiny one falls back to the true keypoints of every line (stage 1's input)."""
    from vmn.config import ConfigError
    from vmn.model.config import MapTrainConfig

    model = load_model(overfit_run[0] / "map.pt").eval()     # eval: no vertex noise, no dropout
    batch = model.encoder(frames)
    with torch.no_grad():
        paper = model(batch, 2)[1]["gen"]
        assert model(batch, 2, keypoint_gate=1e9)[1]["gen"] == paper
        fallback = model(batch, 2, keypoint_gate=1e-9)[1]["gen"]
        assert fallback == pytest.approx(model(batch, 1)[1]["gen"], rel=1e-6) and fallback != paper
    with pytest.raises(ConfigError, match="finetune_keypoint_gate: expected metres >= 0"):
        MapTrainConfig(finetune_keypoint_gate=-1.0)


def test_validation_reports_loss_and_map_ap(frames, tmp_path):
    summary = train(tiny_model_config("lidar"), tiny_train_config(1, val_every=1), frames, frames[:1], tmp_path,
                    **QUIET)
    val = summary["history"][-1]["val"]
    assert {"loss", "gen", "chamfer_mAP", "frechet_mAP"} <= set(val)
    assert 0.0 <= val["chamfer_mAP"] <= 1.0


def test_learning_rate_schedule():
    config = tiny_train_config(10, lr=1.0, warmup_steps=4, decay_epochs=(5, 8), decay_factor=0.1)
    assert learning_rate(config, 0, 10) == pytest.approx(0.25)
    assert learning_rate(config, 3, 10) == pytest.approx(1.0)
    assert learning_rate(config, 49, 10) == pytest.approx(1.0)
    assert learning_rate(config, 50, 10) == pytest.approx(0.1)
    assert learning_rate(config, 80, 10) == pytest.approx(0.01)


def test_a_decay_may_fall_inside_an_epoch():
    config = tiny_train_config(1, lr=1.0, warmup_steps=1, decay_epochs=(0.6,), decay_factor=0.1)
    assert learning_rate(config, 5, 10) == pytest.approx(1.0)
    assert learning_rate(config, 6, 10) == pytest.approx(0.1)


def test_ranks_get_disjoint_equal_shards():
    config = tiny_train_config(1, batch_size=2)
    shards = [epoch_batches(11, config, 0, 0, rank, 2) for rank in range(2)]   # 6 batches, 3 a rank
    assert len(shards[0]) == len(shards[1]) == 3
    seen = [i for shard in shards for batch in shard for i in batch]
    assert sorted(seen) == list(range(11))
    odd = [epoch_batches(9, config, 0, 0, rank, 2) for rank in range(2)]       # 5 batches: one is dropped
    assert len(odd[0]) == len(odd[1]) == 2


@pytest.mark.slow
def test_corrupt_missing_and_mismatched_checkpoints_fail_clearly(overfit_run, tmp_path):
    out, _ = overfit_run
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "absent.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((out / "map.pt").read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(garbage)
    state = load_checkpoint(out / "map.pt")
    state["config"]["map_model"]["d_model"] = 64
    mismatched = tmp_path / "mismatched.pt"
    save_checkpoint(mismatched, {k: v for k, v in state.items() if k not in ("format", "version")})
    with pytest.raises(CheckpointError, match="do not match the model config"):
        load_model(mismatched)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not a VectorMapNet checkpoint"):
        load_model(other)


@pytest.mark.slow
def test_saved_and_loaded_models_predict_identically(frames, overfit_run):
    out, _ = overfit_run
    a, b = load_model(out / "map.pt"), load_model(out / "map.pt")
    pa, pb = a.predict(frames[0]), b.predict(frames[0])
    assert pa.elements and pa.elements == pb.elements
    assert (out / "map.json").is_file() and (out / "last.json").is_file()


@pytest.mark.slow
def test_a_run_may_set_a_trained_models_inference_settings(frames, overfit_run):
    """load_model(inference=...) replaces the score threshold, element cap, vertex window and extent
    rescoring the model was trained with (and nothing it learnt): a threshold of 1 keeps no element,
    a cap of 1 one, a window of 0 puts every vertex on its token's cell centre, extent_tau lowers scores."""
    out, _ = overfit_run
    trained = load_model(out / "map.pt")
    assert len(trained.predict(frames[0]).elements) > 1
    config = dataclasses.replace(trained.config, detector=dataclasses.replace(trained.config.detector,
                                                                               score_threshold=1.0))
    assert load_model(out / "map.pt", inference=config).predict(frames[0]).elements == []
    config.detector.score_threshold, config.detector.max_elements = 0.0, 1
    assert len(load_model(out / "map.pt", inference=config).predict(frames[0]).elements) == 1
    # vertex_window 0: every vertex at its token's cell centre; 16 moves them off it, by at most 16 cells
    config.detector.max_elements, config.generator.vertex_window = 35, 0
    centred = load_model(out / "map.pt", inference=config)
    config.generator.vertex_window = 16
    refined = load_model(out / "map.pt", inference=config)
    grid = centred.encoder.grid
    cells = {}
    for name, model in (("centred", centred), ("refined", refined)):
        points = np.concatenate([e.points for e in model.predict(frames[0]).elements])
        cells[name] = (points - [grid.window.xmin, grid.window.ymin]) / grid.cell - 0.5
    assert np.allclose(cells["centred"], cells["centred"].round(), atol=1e-6)
    assert not np.allclose(cells["refined"], cells["refined"].round(), atol=1e-6)
    assert cells["refined"].shape == cells["centred"].shape
    assert np.abs(cells["refined"] - cells["centred"]).max() <= 16
    # extent_tau rescales each line's score by how far its box strays from its keypoints' box
    config.generator.vertex_window = 0
    config.detector.extent_tau = 1.0
    rescored = load_model(out / "map.pt", inference=config).predict(frames[0]).elements
    plain = centred.predict(frames[0]).elements
    assert [e.points.tolist() for e in rescored] == [e.points.tolist() for e in plain]
    assert all(r.score <= p.score for r, p in zip(rescored, plain))
    assert any(r.score < p.score for r, p in zip(rescored, plain))


@pytest.mark.slow
def test_a_command_changes_only_the_inference_settings_it_names(frames, overfit_run, tmp_path):
    """``predict-map --set map_model.detector.max_elements=1`` changes the cap alone: the
    checkpoint's other inference settings stay, rather than falling back to the defaults."""
    from vmn.model.config import ConfigError, inference_source

    out, _ = overfit_run
    state = load_checkpoint(out / "map.pt")
    state["config"]["map_model"]["detector"]["score_threshold"] = 0.3
    save_checkpoint(tmp_path / "map.pt", state)
    named = inference_source({"map_model": {"detector": {"max_elements": 1}}})
    assert named == {"detector": {"max_elements": 1}, "generator": {}}
    model = load_model(tmp_path / "map.pt", inference=named)
    assert (model.config.detector.max_elements, model.config.detector.score_threshold) == (1, 0.3)
    assert len(model.predict(frames[0]).elements) == 1
    assert inference_source({"map_model": {"modality": "lidar"}}) is None
    assert inference_source({}) is None
    for section, key, value in [("detector", "max_elements", 0), ("detector", "score_threshold", 2.0),
                                ("generator", "top_p", -3.0), ("generator", "nucleus", 0.5)]:
        with pytest.raises(ConfigError, match=key):
            inference_source({"map_model": {section: {key: value}}})
        with pytest.raises(ConfigError, match=key):
            load_model(tmp_path / "map.pt", inference={section: {key: value}})


def test_cli_train_and_predict(frames, tmp_path, monkeypatch):
    import vmn.io
    from eval import cli

    def fake_open_dataset(root, split="test", kind="synthetic"):
        assert Path(root) == tmp_path / "data"
        return {"train": frames, "val": frames[:1], "test": frames}[split]

    monkeypatch.setattr("vmn.datasets.open_dataset", fake_open_dataset, raising=False)
    run = tmp_path / "run"
    common = ["--config", str(Path(__file__).resolve().parents[2] / "configs" / "quick.toml")]
    assert cli.main(["train-map", *common, "--data", str(tmp_path / "data"), "--out", str(run),
                     "--set", "map_model.modality=\"lidar\"", "--set", "map_train.epochs=1", "--no-progress"]) == 0
    assert (run / "map.pt").is_file() and (run / "run.json").is_file()
    maps_path = tmp_path / "maps.jsonl"
    assert cli.main(["predict-map", "--checkpoint", str(run / "map.pt"), "--data", str(tmp_path / "data"),
                     "--split", "test", "--out", str(maps_path)]) == 0
    maps = vmn.io.read_maps(maps_path)
    assert [m.frame_id for m in maps] == [f.frame_id for f in frames]
    assert cli.main(["predict-map", "--checkpoint", str(tmp_path / "nope.pt"), "--data", str(tmp_path / "data"),
                     "--out", str(maps_path)]) == 2


def test_cli_train_map_adds_the_train_splits_of_extra_datasets(tmp_path, monkeypatch):
    from eval import cli

    frames = toy_frames(5, seed=1, n_ground=2000)
    splits = {"main": {"train": frames[:2], "val": frames[:1]}, "extra": {"train": frames[2:5], "val": []}}
    monkeypatch.setattr("vmn.datasets.open_dataset",
                        lambda root, split="test", kind="synthetic": splits[Path(root).name][split], raising=False)
    run = tmp_path / "run"
    config = Path(__file__).resolve().parents[2] / "configs" / "quick.toml"
    assert cli.main(["train-map", "--config", str(config), "--data", str(tmp_path / "main"),
                     "--extra-data", str(tmp_path / "extra"), "--out", str(run),
                     "--set", "map_model.modality=\"lidar\"", "--set", "map_train.epochs=1",
                     "--set", "map_train.batch_size=1", "--no-progress"]) == 0
    card = json.loads((run / "map.json").read_text())
    assert card["history"][-1]["step"] == 5                     # 2 + 3 frames, batch 1
    assert card["extra_data"] == [{"data": str(tmp_path / "extra"), "data_manifest_sha256": None, "train_frames": 3}]
    splits["extra"]["train"] = []
    assert cli.main(["train-map", "--config", str(config), "--data", str(tmp_path / "main"),
                     "--extra-data", str(tmp_path / "extra"), "--out", str(tmp_path / "run2"), "--no-progress"]) == 2


DDP_SCRIPT = """
import os, sys, torch
torch.set_num_threads(1)
sys.path.insert(0, {helpers!r})
from test_model_helpers import tiny_model_config, tiny_train_config
from vmn.model.synthetic import toy_frames
from vmn.model.train import train
summary = train(tiny_model_config("lidar"), tiny_train_config(2, batch_size=1), toy_frames(4, n_ground=2000), [],
                {out!r}, seed=0, progress=False)
with open(os.path.join({out!r}, "rank" + os.environ["RANK"] + ".txt"), "w") as handle:
    handle.write(f"steps {{summary['history'][-1]['step']}} world {{summary['world_size']}}")
"""


@pytest.mark.slow
def test_ddp_with_two_gloo_processes(tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT.format(helpers=str(Path(__file__).parent), out=str(tmp_path / "run")))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             str(script)], capture_output=True, text=True, env=env,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    # 4 frames, batch 1, 2 ranks: 2 steps an epoch on each rank, 2 epochs.
    for rank in (0, 1):
        assert (tmp_path / "run" / f"rank{rank}.txt").read_text() == "steps 4 world 2"
    assert load_checkpoint(tmp_path / "run" / "map.pt")["model"]


@pytest.mark.slow
def test_predicting_in_two_processes_gives_the_maps_of_one(frames, overfit_run):
    """``workers=2`` shares the same batches out to two forked processes of one thread each:
    greedy maps equal those of one process with one thread (this module's setting), in order."""
    out, _ = overfit_run
    model = load_model(out / "map.pt")
    alone = predict_frames(model, frames, batch_size=1)
    shared = predict_frames(model, frames, batch_size=1, workers=2)
    assert [m.frame_id for m in shared] == [f.frame_id for f in frames]
    assert any(m.elements for m in alone)
    assert [m.elements for m in shared] == [m.elements for m in alone]


@pytest.mark.slow
def test_top_p_maps_depend_on_the_seed_alone_not_on_workers_or_earlier_draws(frames, overfit_run):
    """Each batch draws from a generator seeded by ``seed`` and the batch: the same maps from one
    process or two, whatever drew random numbers before."""
    out, _ = overfit_run
    trained = load_model(out / "map.pt")
    sampling = dataclasses.replace(trained.config, generator=dataclasses.replace(trained.config.generator,
                                                                                 decoding="top_p", top_p=0.9))
    model = load_model(out / "map.pt", inference=sampling)
    alone = predict_frames(model, frames, batch_size=1, seed=7)
    torch.rand(10)
    shared = predict_frames(model, frames, batch_size=1, workers=2, seed=7)
    assert any(m.elements for m in alone)
    assert [m.elements for m in shared] == [m.elements for m in alone]


def _untrained_checkpoint(path, poison=None):
    """A tiny untrained LiDAR model's checkpoint; ``poison(state_dict)`` edits its weights first."""
    from vmn.model.config import to_dict
    from vmn.model.vectormapnet import VectorMapNet

    config = tiny_model_config("lidar")
    weights = VectorMapNet(config).state_dict()
    if poison is not None:
        poison(weights)
    save_checkpoint(path, {"config": {"map_model": to_dict(config)}, "model": weights})
    return path


def _first_bias_nan(weights):
    name = next(k for k in weights if k.endswith("bias"))
    weights[name][0] = float("nan")


def test_a_model_with_non_finite_weights_is_refused_by_name(frames, tmp_path, monkeypatch, capsys):
    """It used to predict maps of 0 elements and exit 0."""
    from eval import cli

    broken = _untrained_checkpoint(tmp_path / "broken.pt", _first_bias_nan)
    with pytest.raises(CheckpointError, match=r"broken\.pt: weights .* not finite"):
        load_model(broken)
    with pytest.raises(CheckpointError, match="not finite"):
        load_checkpoint(broken)   # what --resume and --init-from read
    monkeypatch.setattr("vmn.datasets.open_dataset", lambda root, split="test", kind="synthetic": frames,
                        raising=False)
    capsys.readouterr()
    assert cli.main(["predict-map", "--checkpoint", str(broken), "--data", str(tmp_path / "data"),
                     "--out", str(tmp_path / "maps.jsonl")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{broken}: weights" in err
    assert not (tmp_path / "maps.jsonl").exists()


def test_non_finite_detections_are_an_error_not_an_empty_or_invented_map(frames, tmp_path):
    """Finite weights can still overflow: infinite class logits made every query a detection."""

    def overflowing(weights):
        for name in weights:
            if name.startswith("detector.class_heads") and name.endswith("2.weight"):
                weights[name].fill_(3e38)

    model = load_model(_untrained_checkpoint(tmp_path / "huge.pt", overflowing))
    with pytest.raises(ValueError, match=f"{frames[0].frame_id}: the map model's detections are not finite"):
        model.predict(frames[0])
    with pytest.raises(ValueError, match="not finite"):
        predict_frames(model, frames, batch_size=2)
    assert load_model(_untrained_checkpoint(tmp_path / "fine.pt")).predict(frames[0]).frame_id == frames[0].frame_id
