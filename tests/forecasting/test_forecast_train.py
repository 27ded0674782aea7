import json

import numpy as np
import pytest
import torch

import forecasting
import forecasting.train
from forecasting import checkpoint
from forecasting.inference import forecast_records, read_forecasts, write_forecasts
from forecasting.map_sources import GroundTruthMap, NoMap
from forecasting.model import ForecastModelConfig
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.train import ForecastTrainConfig, train
from vmn.io import file_hash

TINY = ForecastModelConfig(d_model=32, feedforward=64, motion_layers=1, map_layers=1, social_layers=1,
                           subgraph_layers=2, num_regions=3, proposals_per_region=2, num_modes=3,
                           max_polylines=6, polyline_points=8)
DATA = ForecastDataConfig(max_neighbors=4)


def fit(frames, out, source=None, name="gt", epochs=2, resume=False, seed=0, keep="last", lr=1e-3, init_from=None):
    source = GroundTruthMap() if source is None else source
    train_samples = extract_samples(frames["train"][:10], source, DATA)
    val_samples = extract_samples(frames["val"][:4], source, DATA)
    config = ForecastTrainConfig(epochs=epochs, batch_size=32, num_threads=1, keep=keep, lr=lr)
    return train(train_samples, val_samples, TINY, config, DATA, out, name, seed=seed, resume=resume,
                 progress=False, init_from=init_from)


def test_training_writes_safe_checkpoints_and_a_log(synthetic_frames, tmp_path):
    result = fit(synthetic_frames, tmp_path)
    assert result["last"]["epoch"] == 2 and np.isfinite(result["best"]["minFDE"])
    for name in ("model.pt", "checkpoint.pt"):
        payload = torch.load(tmp_path / name, weights_only=True)
        assert payload["format"] == checkpoint.FORMAT and payload["meta"]["map_source"] == "gt"
    lines = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [line["epoch"] for line in lines] == [1, 2]
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


@pytest.mark.slow
def test_same_seed_same_numbers_and_resume_matches(synthetic_frames, tmp_path, monkeypatch):
    straight = fit(synthetic_frames, tmp_path / "a", epochs=2)
    again = fit(synthetic_frames, tmp_path / "b", epochs=2)
    assert straight["last"] == again["last"]
    # Interrupt the run during its second epoch's validation, then resume it.
    calls = []
    real_evaluate = forecasting.train.evaluate

    def interrupted(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_evaluate(*args)

    monkeypatch.setattr(forecasting.train, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fit(synthetic_frames, tmp_path / "c", epochs=2)
    monkeypatch.setattr(forecasting.train, "evaluate", real_evaluate)
    assert torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["epoch"] == 1
    resumed = fit(synthetic_frames, tmp_path / "c", epochs=2, resume=True)
    assert resumed["last"] == straight["last"]
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["model"]
    c = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], c[k]) for k in a)
    assert [json.loads(x)["epoch"] for x in (tmp_path / "c" / "log.jsonl").read_text().splitlines()] == [1, 2]
    with pytest.raises(ValueError, match="resume with the same settings"):
        fit(synthetic_frames, tmp_path / "c", epochs=3, resume=True)
    other = fit(synthetic_frames, tmp_path / "d", epochs=2, seed=1)
    assert other["last"]["minFDE"] != straight["last"]["minFDE"]


@pytest.mark.slow
def test_init_from_starts_from_the_given_weights_and_regions(synthetic_frames, tmp_path):
    fit(synthetic_frames, tmp_path / "gt", seed=1)
    start = checkpoint.load(tmp_path / "gt" / "model.pt")["model"]
    # With a vanishing learning rate the weights stay where they began: at the given model's...
    fit(synthetic_frames, tmp_path / "warm", epochs=1, lr=1e-12, init_from=tmp_path / "gt" / "model.pt")
    warm = checkpoint.load(tmp_path / "warm" / "model.pt")["model"]
    assert all(torch.allclose(warm[name], start[name], atol=1e-6) for name in start)
    # The model file records what it began from (a card and the benchmark check it).
    started_from = checkpoint.load(tmp_path / "warm" / "model.pt")["meta"]["init_from"]
    assert started_from == file_hash(tmp_path / "gt" / "model.pt")
    assert checkpoint.load(tmp_path / "gt" / "model.pt")["meta"]["init_from"] is None
    # ...and, without it, at a fresh initialisation far from them.
    fit(synthetic_frames, tmp_path / "cold", epochs=1, lr=1e-12)
    cold = checkpoint.load(tmp_path / "cold" / "model.pt")["model"]
    assert not all(torch.allclose(cold[name], start[name], atol=1e-3) for name in start)
    fit(synthetic_frames, tmp_path / "none", source=NoMap(), name="none", epochs=1)
    # A resumed warm run keeps that record although it no longer loads the starting model.
    fit(synthetic_frames, tmp_path / "warm", epochs=2, lr=1e-12, init_from=tmp_path / "gt" / "model.pt")
    state = checkpoint.load(tmp_path / "warm" / "checkpoint.pt")
    checkpoint.save(tmp_path / "warm" / "checkpoint.pt", {**state, "epoch": 1})   # as if stopped after epoch 1
    (tmp_path / "warm" / "model.pt").unlink()
    (tmp_path / "gt" / "model.pt").rename(tmp_path / "gt" / "moved.pt")
    fit(synthetic_frames, tmp_path / "warm", epochs=2, lr=1e-12, resume=True)
    assert checkpoint.load(tmp_path / "warm" / "model.pt")["meta"]["init_from"] == started_from
    with pytest.raises(ValueError, match="--init-from needs"):
        fit(synthetic_frames, tmp_path / "bad", epochs=1, init_from=tmp_path / "none" / "model.pt")


def test_corrupt_or_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no such checkpoint"):
        forecasting.load_model(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="not a readable checkpoint"):
        forecasting.load_model(tmp_path / "bad.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(checkpoint.CheckpointError, match="not a forecaster checkpoint"):
        forecasting.load_model(tmp_path / "other.pt")


def test_load_model_predicts_world_frame_forecasts(synthetic_frames, tmp_path):
    fit(synthetic_frames, tmp_path, epochs=1)
    model = forecasting.load_model(tmp_path / "model.pt")
    frame = synthetic_frames["test"][3]
    # The closed loop passes histories up to now: cut the tracks at the frame's time.
    histories = []
    for t in frame.agents:
        keep = t.timestamps <= frame.timestamp + 1e-6
        histories.append(type(t)(t.track_id, t.agent_type, t.timestamps[keep], t.x[keep], t.y[keep],
                                 t.heading[keep], t.speed[keep], t.length, t.width, t.valid[keep]))
    forecasts = model.predict(histories, frame.gt_map, frame.ego_pose)
    assert len(forecasts) == len(histories)
    for track, forecast in zip(histories, forecasts):
        assert forecast.trajectories.shape == (3, 30, 2)
        np.testing.assert_allclose(forecast.timestamps[0], track.timestamps[-1] + 0.1)
        # World frame: the first predicted step is near the track's last position.
        start = np.array([track.x[-1], track.y[-1]])
        assert np.linalg.norm(forecast.trajectories[:, 0] - start, axis=1).min() < 5.0
    # Same as the sample path: predict() == predict_samples() moved to the world.
    samples = [s for s in extract_samples([frame], GroundTruthMap(), model.data_config)]
    trajs, probs = model.predict_samples(samples)
    by_id = {t.track_id: f for t, f in zip(histories, forecasts)}
    for s, traj, p in zip(samples, trajs, probs):
        world = traj @ s.world_from_agent[:2, :2].T + s.world_from_agent[:2, 2]
        np.testing.assert_allclose(by_id[s.track_id].trajectories, world, atol=1e-4)
        np.testing.assert_allclose(by_id[s.track_id].probabilities, p, atol=1e-6)
    with pytest.raises(ValueError, match="give it a map"):
        model.predict(histories, None)
    # The forecast file round-trips.
    write_forecasts(tmp_path / "f.jsonl", forecast_records(samples, trajs, probs))
    read = read_forecasts(tmp_path / "f.jsonl")
    assert [(f, t) for f, t, _ in read] == [(s.frame_id, s.track_id) for s in samples]
    np.testing.assert_allclose(read[0][2].probabilities, probs[0], atol=1e-12)


def test_none_model_predicts_without_a_map(synthetic_frames, tmp_path):
    fit(synthetic_frames, tmp_path, source=NoMap(), name="none", epochs=1)
    model = forecasting.load_model(tmp_path / "model.pt")
    assert not model.uses_map
    frame = synthetic_frames["test"][0]
    a = model.predict(frame.agents[:3], None)
    b = model.predict(frame.agents[:3], frame.gt_map)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.trajectories, y.trajectories)


def test_bad_forecast_file(tmp_path):
    path = tmp_path / "f.jsonl"
    path.write_text('{"schema_version": 1, "frame_id": "a/1", "track_id": "x", "timestamps": [0.1],'
                    ' "trajectories": [[[0, 0]]], "probabilities": [0.5]}\n')
    with pytest.raises(ValueError, match=r"f.jsonl:1: probabilities"):
        read_forecasts(path)


def test_mirroring_a_batch_equals_cutting_samples_from_the_mirrored_world():
    """``mirrored`` flips y in every agent frame; that must be exactly the batch of the same
    scene reflected across the world's x axis (poses, tracks and map all y -> -y)."""
    from forecast_helpers import frame_with, straight_track, times
    from forecasting.encoding import collate, mirrored
    from vmn.types import MapElement

    elements = [MapElement("divider", [[-30.0, 1.75], [30.0, 2.5]]),
                MapElement("boundary", [[-30.0, -5.0], [0.0, -5.0], [30.0, -8.0]]),
                MapElement("ped_crossing", [[10.0, -3.0], [14.0, -3.0], [14.0, 3.0], [10.0, 3.0], [10.0, -3.0]])]

    def scene(sign):
        agents = [straight_track("a", 5.0, sign * 2.0, sign * 0.3, 8.0, times()),
                  straight_track("b", -6.0, sign * -3.0, sign * -0.2, 5.0, times()),
                  straight_track("c", 12.0, sign * 1.0, sign * 2.9, 3.0, times())]
        mirrored_elements = [MapElement(e.label, e.points * [1.0, sign]) for e in elements]
        return frame_with(agents, ego_xy=(1.0, sign * 0.5), ego_yaw=sign * 0.1, elements=mirrored_elements)

    def batch(frame):
        return collate(extract_samples([frame], GroundTruthMap(), DATA), DATA.max_neighbors, 6, 8)

    original, reflected = batch(scene(1.0)), batch(scene(-1.0))
    flipped = mirrored(original, torch.ones(len(original["history"]), dtype=torch.bool))
    assert len(original["history"]) == 3
    for key in original:
        torch.testing.assert_close(flipped[key], reflected[key], atol=1e-5, rtol=0.0)
    kept = mirrored(original, torch.zeros(len(original["history"]), dtype=torch.bool))
    assert all(torch.equal(kept[key], original[key]) for key in original)
    assert not torch.equal(flipped["future"], original["future"])


def test_training_with_mirroring_runs_and_is_deterministic(synthetic_frames, tmp_path):
    samples = extract_samples(synthetic_frames["train"][:6], GroundTruthMap(), DATA)
    val = extract_samples(synthetic_frames["val"][:2], GroundTruthMap(), DATA)
    config = ForecastTrainConfig(epochs=1, batch_size=32, num_threads=1, mirror_prob=0.5)
    first = train(samples, val, TINY, config, DATA, tmp_path / "a", "gt", seed=0, progress=False)
    second = train(samples, val, TINY, config, DATA, tmp_path / "b", "gt", seed=0, progress=False)
    assert first["last"]["minFDE"] == second["last"]["minFDE"]
    with pytest.raises(ValueError, match="mirror_prob"):
        ForecastTrainConfig(mirror_prob=1.5)


@pytest.mark.parametrize("keep", ["last", "best_val"])
def test_model_pt_is_the_epoch_that_keep_names(synthetic_frames, tmp_path, keep):
    fit(synthetic_frames, tmp_path, epochs=3, keep=keep)
    val = [json.loads(line)["minFDE"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    kept = torch.load(tmp_path / "model.pt", weights_only=True)
    expected_epoch = 3 if keep == "last" else int(np.argmin(val)) + 1
    assert kept["metrics"]["epoch"] == expected_epoch
    assert kept["metrics"]["minFDE"] == val[expected_epoch - 1]
    if keep == "last":
        last = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["model"]
        assert all(torch.equal(kept["model"][k], last[k]) for k in last)
    with pytest.raises(ValueError, match="keep must be one of"):
        ForecastTrainConfig(keep="best")


DDP_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from test_forecast_train import ddp_fit
result = ddp_fit({out!r}, batch_size=8)
with open({out!r} + "/rank-" + __import__("os").environ["RANK"] + ".txt", "w") as handle:
    handle.write(str(result["world_size"]))
"""


def ddp_fit(out, batch_size):
    """32 training samples without mirroring: 2 processes with batches of 8 take the steps that
    one takes with batches of 16."""
    from forecasting.synthetic import make_frames

    train_samples = extract_samples(make_frames(4, 1, "train"), GroundTruthMap(), DATA)[:32]
    val_samples = extract_samples(make_frames(1, 2, "val"), GroundTruthMap(), DATA)
    config = ForecastTrainConfig(epochs=2, batch_size=batch_size, num_threads=1, mirror_prob=0.0)
    return train(train_samples, val_samples, TINY, config, DATA, out, "gt", seed=0, progress=False)


@pytest.mark.slow
def test_ddp_with_two_gloo_processes_equals_one_process_with_twice_the_batch(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    single = ddp_fit(str(tmp_path / "single"), batch_size=16)
    assert single["world_size"] == 1
    script = tmp_path / "ddp_fit.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).parent), out=str(tmp_path / "ddp")))
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script)], capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert [(tmp_path / "ddp" / f"rank-{r}.txt").read_text() for r in (0, 1)] == ["2", "2"]
    ddp = torch.load(tmp_path / "ddp" / "model.pt", weights_only=True)["model"]
    alone = torch.load(tmp_path / "single" / "model.pt", weights_only=True)["model"]
    assert ddp.keys() == alone.keys()
    # Summation order differs, and Adam scales the float noise of gradients that are zero in exact
    # arithmetic (attention key biases, the confidence bias) up to ~4e-5.
    def largest_difference(a, b):
        return max((a[name] - b[name]).abs().max().item() for name in a)

    assert largest_difference(ddp, alone) < 1e-4
    # The tolerance can fail: one process with batches of 8 (other steps) ends elsewhere.
    other = ddp_fit(str(tmp_path / "other"), batch_size=8)
    assert other["world_size"] == 1
    assert largest_difference(torch.load(tmp_path / "other" / "model.pt", weights_only=True)["model"], alone) > 1e-3
    lines = (tmp_path / "ddp" / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2]   # one log, written by rank 0


def test_a_forecaster_with_non_finite_weights_is_refused_by_name(synthetic_frames, tmp_path, capsys):
    from eval.cli import main

    fit(synthetic_frames, tmp_path, epochs=1)
    payload = checkpoint.load(tmp_path / "model.pt")
    name = next(k for k, v in payload["model"].items() if v.is_floating_point())
    payload["model"][name].view(-1)[0] = float("inf")
    broken = tmp_path / "broken.pt"
    checkpoint.save(broken, {k: v for k, v in payload.items() if k not in ("format", "version")})
    with pytest.raises(checkpoint.CheckpointError, match=rf"broken\.pt: weights '{name}' are not finite"):
        forecasting.load_model(broken)
    with pytest.raises(checkpoint.CheckpointError, match="not finite"):
        checkpoint.load(broken)   # what --resume and --init-from read
    capsys.readouterr()
    assert main(["closed-loop", "--map-source", "gt", "--forecaster", str(broken), "--episodes", "1",
                 "--out", str(tmp_path / "loop")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{broken}: weights '{name}' are not finite" in err
