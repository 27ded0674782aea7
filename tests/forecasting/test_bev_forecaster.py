"""The forecaster that reads the mapper's BEV features (map sources pred+bev and bev)."""
import dataclasses
import json

import numpy as np
import pytest
import torch
from test_forecast_cli import _script

from eval.cli import main
from forecasting import checkpoint
from forecasting.bev_tokens import sample_features, with_bev
from forecasting.encoding import collate, mirrored
from forecasting.frames_io import write_frames
from forecasting.inference import load_model
from forecasting.map_sources import NoMap, reads_bev, reads_vector_map
from forecasting.model import BEV_BRANCH_FIELDS, ForecastModelConfig, build
from forecasting.rts import select_modes
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.synthetic import make_frames
from forecasting.train import ForecastTrainConfig, _initial_weights, _parameter_groups, collate_for
from forecasting.transforms import apply, invert
from vmn.model.bev_features import BevFeatureError, BevFeatures
from vmn.types import DEFAULT_WINDOW, Window

TINY = ForecastModelConfig(d_model=32, feedforward=64, motion_layers=1, map_layers=1, social_layers=1,
                           subgraph_layers=2, num_regions=3, proposals_per_region=2, num_modes=3,
                           max_polylines=6, polyline_points=8, bev_channels=4)
SHAPE = (4, 10, 20)   # C, H, W over the default 60 x 30 m window: 3 m cells


def coordinate_features(window: Window = DEFAULT_WINDOW, shape=SHAPE) -> np.ndarray:
    """[C, H, W]: channel 0 the x of each cell centre, 1 its y, 2 ones, 3 x + y: bilinear sampling
    between cell centres gives a point's own coordinates back."""
    c, h, w = shape
    width, height = window.size
    x = window.xmin + (np.arange(w) + 0.5) * width / w
    y = window.ymin + (np.arange(h) + 0.5) * height / h
    grid_x, grid_y = np.meshgrid(x, y)                                    # [H, W], rows follow y
    return np.stack([grid_x, grid_y, np.ones_like(grid_x), grid_x + grid_y]).astype(np.float32)


def write_features(folder, frame_ids, features, fingerprint="f" * 64, window=None):
    """A BEV feature folder as `predict-map --bev-out` writes it (format: vmn/model/bev_features.py)."""
    folder.mkdir(parents=True, exist_ok=True)
    array = np.stack([features] * len(frame_ids)).astype(np.float16)
    np.save(folder / "bev.npy", array)
    card = {"frame_ids": list(frame_ids), "shape": list(features.shape), "dtype": "float16",
            "checkpoint_sha256": None, "bev_weights": fingerprint}
    if window is not None:
        card["window"] = window
    (folder / "bev.json").write_text(json.dumps(card))
    return folder


def test_sources():
    assert [s for s in ("none", "gt", "pred", "pred+bev", "bev") if reads_bev(s)] == ["pred+bev", "bev"]
    assert [s for s in ("none", "gt", "pred", "pred+bev", "bev") if not reads_vector_map(s)] == ["none", "bev"]


def centres_clamped(points, window=DEFAULT_WINDOW, shape=SHAPE):
    """Points clamped to the outermost cell centres: what bilinear reading of a coordinate map gives."""
    _, h, w = shape
    cx, cy = window.size[0] / w, window.size[1] / h
    return np.stack([np.clip(points[:, 0], window.xmin + cx / 2, window.xmax - cx / 2),
                     np.clip(points[:, 1], window.ymin + cy / 2, window.ymax - cy / 2)], axis=-1)


def test_features_are_read_bilinearly_at_the_point_and_masked_outside():
    features = torch.from_numpy(coordinate_features())
    points = np.array([[0.0, 0.0], [7.3, -4.1], [-25.0, 12.0], [29.5, -14.9], [31.0, 0.0], [0.0, -16.0]])
    values, inside = sample_features(features, points, DEFAULT_WINDOW)
    assert values.dtype == np.float16 and inside.tolist() == [True, True, True, True, False, False]
    np.testing.assert_allclose(values[:3, :2], points[:3], atol=0.02)      # float16 of a few metres
    np.testing.assert_allclose(values[3, :2], [28.5, -13.5], atol=0.02)    # the edge cell's centre
    np.testing.assert_allclose(values[:4, 2], 1.0)
    assert not values[4:].any()


@pytest.mark.parametrize("seed", range(5))
def test_tokens_are_the_features_at_the_agent_frame_points(synthetic_frames, tmp_path, seed):
    """Property: wherever the agent stands and however it is turned, token t holds the ego-frame
    coordinates of agent-frame point t (read from a coordinate feature map)."""
    frames = synthetic_frames["test"]
    samples = extract_samples(frames, NoMap())
    rng = np.random.default_rng(seed)
    picked = [samples[i] for i in rng.choice(len(samples), 6, replace=False)]
    folder = write_features(tmp_path / "bev", [f.frame_id for f in frames], coordinate_features())
    out = with_bev(picked, BevFeatures(folder), TINY.bev_points)
    for sample in out:
        ego = apply(invert(sample.agent_from_ego), TINY.bev_points)                  # [T, 2]
        assert sample.bev_valid.tolist() == DEFAULT_WINDOW.contains(ego).tolist()
        inside = sample.bev_valid
        np.testing.assert_allclose(sample.bev[inside, :2].astype(np.float64), centres_clamped(ego[inside]),
                                   atol=0.02)
        assert not sample.bev[~inside].any()


def test_a_frame_without_features_is_refused(synthetic_frames, tmp_path):
    frames = synthetic_frames["test"]
    folder = write_features(tmp_path / "bev", [f.frame_id for f in frames[1:]], coordinate_features())
    samples = [s for s in extract_samples(frames, NoMap()) if s.frame_id == frames[0].frame_id]
    with pytest.raises(BevFeatureError, match="no BEV features for frame"):
        with_bev(samples, BevFeatures(folder), TINY.bev_points)


def test_folders_must_agree(tmp_path):
    write_features(tmp_path / "a", ["s/1"], coordinate_features())
    write_features(tmp_path / "b", ["s/2"], coordinate_features(), fingerprint="e" * 64)
    write_features(tmp_path / "c", ["s/1"], coordinate_features())
    write_features(tmp_path / "d", ["s/3"], coordinate_features(), window=[-20.0, 20.0, -10.0, 10.0])
    with pytest.raises(BevFeatureError, match="2 different BEV extractors"):
        BevFeatures(tmp_path / "a", tmp_path / "b")
    with pytest.raises(BevFeatureError, match="in another file too"):
        BevFeatures(tmp_path / "a", tmp_path / "c")
    with pytest.raises(BevFeatureError, match="2 windows"):
        BevFeatures(tmp_path / "a", tmp_path / "d")
    assert BevFeatures(tmp_path / "a").window == DEFAULT_WINDOW   # a card without a window: the default
    assert BevFeatures(tmp_path / "d").window == Window(-20.0, 20.0, -10.0, 10.0)


@pytest.fixture(scope="module")
def bev_samples(synthetic_frames, tmp_path_factory):
    frames = synthetic_frames["train"][:10]
    rng = np.random.default_rng(0)
    features = rng.normal(size=SHAPE).astype(np.float32)
    folder = write_features(tmp_path_factory.mktemp("bev"), [f.frame_id for f in frames], features)
    return with_bev(extract_samples(frames, NoMap()), BevFeatures(folder), TINY.bev_points)


def bev_batch(samples, config=TINY):
    return collate(samples, 4, config.max_polylines, config.polyline_points, bev_points=config.bev_points)


def test_collate_and_a_mirrored_sample_reads_no_features(bev_samples):
    batch = bev_batch(bev_samples[:5])
    t = len(TINY.bev_points)
    assert batch["bev"].shape == (5, t, 4) and batch["bev"].dtype == torch.float16
    assert batch["bev_valid"].shape == (5, t) and batch["bev_points"].shape == (5, t, 2)
    flip = torch.tensor([True, False, True, False, False])
    out = mirrored(batch, flip)
    assert batch["bev_valid"][flip].any() and not out["bev_valid"][flip].any()
    assert torch.equal(out["bev_valid"][~flip], batch["bev_valid"][~flip])
    assert torch.equal(out["bev_points"][flip, :, 1], -batch["bev_points"][flip, :, 1])
    assert torch.equal(out["bev_points"][~flip], batch["bev_points"][~flip])
    with pytest.raises(ValueError, match="BEV features"):
        bev_batch([dataclasses.replace(bev_samples[0], bev=None)])


def test_masked_tokens_change_nothing_and_features_do(bev_samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=False, use_bev=True).eval()
    batch = bev_batch(bev_samples[:16])
    with torch.no_grad():
        model.bev_gate.fill_(0.5)          # open: a new model's gate is shut (next test)
        base = model(batch)[0]
        masked = dict(batch, bev_valid=torch.zeros_like(batch["bev_valid"]))
        other = dict(masked, bev=torch.randn_like(batch["bev"].float()).half())
        assert torch.equal(model(masked)[0], model(other)[0])          # a masked token is never read
        assert not torch.allclose(model(dict(batch, bev=other["bev"]))[0], base)


def test_a_warm_started_gated_forecaster_predicts_exactly_as_its_twin(bev_samples):
    torch.manual_seed(0)
    twin = build(TINY, 11, 30, use_map=False).eval()
    model = build(TINY, 11, 30, use_map=False, use_bev=True).eval()
    model.load_state_dict({**model.state_dict(), **twin.state_dict()})
    batch = bev_batch(bev_samples[:16])
    with torch.no_grad():
        assert torch.equal(model(batch)[0], twin(batch)[0]) and torch.equal(model(batch)[1], twin(batch)[1])
    ungated = build(dataclasses.replace(TINY, bev_gate=False), 11, 30, use_map=False, use_bev=True).eval()
    ungated.load_state_dict({**ungated.state_dict(), **twin.state_dict()})
    with torch.no_grad():
        assert not torch.allclose(ungated(batch)[0], twin(batch)[0])
    projected = build(dataclasses.replace(TINY, bev_gate=False, bev_projection=True), 11, 30, use_map=False,
                      use_bev=True).eval()
    projected.load_state_dict({**projected.state_dict(), **twin.state_dict()})
    with torch.no_grad():
        assert torch.equal(projected(batch)[0], twin(batch)[0]) and torch.equal(projected(batch)[1], twin(batch)[1])
        projected.bev_projection.weight.fill_(0.01)      # once the projection moves, the features count
        assert not torch.allclose(projected(batch)[0], twin(batch)[0])
    with pytest.raises(ValueError, match="bev_projection replaces the scalar gate"):
        dataclasses.replace(TINY, bev_projection=True)


def test_inference_fast_path_gives_the_same_bits(bev_samples):
    torch.manual_seed(1)
    model = build(TINY, 11, 30, use_map=False, use_bev=True).eval()
    with torch.no_grad():
        model.bev_gate.fill_(0.3)
    batch = bev_batch(bev_samples[:24])
    with torch.inference_mode():
        expected = select_modes(*model(batch), TINY.num_modes)
        got = model.modes(batch, TINY.num_modes)
    assert torch.equal(expected[0], got[0]) and torch.equal(expected[1], got[1])


def test_a_bev_forecaster_starts_from_its_twin_without_bev(tmp_path):
    torch.manual_seed(0)
    twin = build(TINY, 11, 30, use_map=True)
    meta = {"model_config": dataclasses.asdict(TINY), "data_config": dataclasses.asdict(ForecastDataConfig()),
            "use_map": True, "map_source": "gt", "history_steps": 11, "future_steps": 30, "init_from": None}
    checkpoint.save(tmp_path / "gt.pt", {"meta": meta, "model": twin.state_dict()})
    model = build(TINY, 11, 30, use_map=True, use_bev=True)
    weights = _initial_weights(tmp_path / "gt.pt", model)
    model.load_state_dict(weights)
    for name, value in twin.state_dict().items():
        assert torch.equal(model.state_dict()[name], value)
    assert any(name.startswith("bev_") for name in weights)
    with pytest.raises(ValueError, match="--init-from"):     # not from a model without a map
        _initial_weights(tmp_path / "gt.pt", build(TINY, 11, 30, use_map=False, use_bev=True))
    wider = dataclasses.replace(TINY, d_model=64, feedforward=128)
    with pytest.raises(ValueError, match="--init-from"):
        _initial_weights(tmp_path / "gt.pt", build(wider, 11, 30, use_map=True, use_bev=True))


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_the_bev_branch_learns_at_its_own_rate(bev_samples, scale):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=False, use_bev=True)
    with torch.no_grad():
        model.bev_gate.fill_(0.5)        # open, so that every BEV parameter has a gradient
    train_config = ForecastTrainConfig(lr=1e-3, weight_decay=0.0, bev_lr_scale=scale)
    groups = _parameter_groups(model, train_config)
    assert len(groups) == (1 if scale == 1.0 else 2)
    assert sum(len(g["params"]) for g in groups) == len(list(model.parameters()))
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    optimizer = torch.optim.AdamW(groups, lr=train_config.lr, weight_decay=0.0)
    trajectories, logits = model(bev_batch(bev_samples[:16]))
    (trajectories.square().mean() + logits.square().mean()).backward()
    optimizer.step()
    # Adam's first step moves every parameter with a gradient by about its group's learning rate.
    for name, p in model.named_parameters():
        moved = (p.detach() - before[name]).abs().max().item()
        expected = 1e-3 * (scale if name.startswith("bev_") else 1.0)
        assert expected * 0.5 < moved < expected * 1.01, name


def test_bev_lr_scale_must_be_positive_and_finite():
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="bev_lr_scale"):
            ForecastTrainConfig(bev_lr_scale=bad)
    model = build(TINY, 11, 30, use_map=False)       # no BEV branch: one group whatever the scale
    assert len(_parameter_groups(model, ForecastTrainConfig(bev_lr_scale=10.0))) == 1


def test_a_bev_forecaster_refuses_samples_without_features(bev_samples):
    model = build(TINY, 11, 30, use_map=False, use_bev=True)
    with pytest.raises(ValueError, match="reads the mapper's BEV features"):
        collate_for(model, [dataclasses.replace(s, bev=None) for s in bev_samples[:3]], ForecastDataConfig())


QUICK = ["--set", "forecast_train.epochs=1", "--set", "forecast_train.num_threads=1",
         "--set", "forecast_model.d_model=32", "--set", "forecast_model.feedforward=64",
         "--set", "forecast_model.motion_layers=1", "--set", "forecast_model.map_layers=1",
         "--set", "forecast_model.num_regions=3", "--set", "forecast_model.proposals_per_region=2",
         "--set", "forecast_model.num_modes=3", "--set", "forecast_data.max_neighbors=3",
         "--set", "forecast_model.bev_channels=4"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    for split, seed in (("train", 1), ("val", 2), ("test", 3)):
        frames = make_frames(1, seed, split)
        write_frames(root / split / "frames.jsonl", frames)
        write_features(root / f"bev-{split}", [f.frame_id for f in frames],
                       np.random.default_rng(seed).normal(size=SHAPE).astype(np.float32))
    return root


def test_cli_refuses_a_bev_source_without_features_and_features_without_one(dataset, tmp_path, capsys):
    assert main(["train-forecast", "--map-source", "bev", "--data", str(dataset), "--out", str(tmp_path / "a"),
                 "--no-progress", *QUICK]) == 2
    assert main(["train-forecast", "--map-source", "gt", "--bev-features", str(dataset / "bev-test"),
                 "--data", str(dataset), "--out", str(tmp_path / "b"), "--no-progress", *QUICK]) == 2
    err = capsys.readouterr().err
    assert err.count("--bev-features goes with --map-source pred+bev or bev") == 2 and "Traceback" not in err
    folders = [arg for split in ("train", "val", "test") for arg in ("--bev-features", str(dataset / f"bev-{split}"))]
    assert main(["train-forecast", "--map-source", "bev", "--data", str(dataset), "--out", str(tmp_path / "c"),
                 "--no-progress", *folders, *QUICK[:-2]]) == 2     # the default 128 channels, features of 4
    assert "give --set forecast_model.bev_channels=4" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_trains_and_scores_a_bev_forecaster(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    folders = [arg for split in ("train", "val", "test") for arg in ("--bev-features", str(dataset / f"bev-{split}"))]
    assert main(["train-forecast", "--map-source", "bev", "--data", str(dataset), "--out", str(out),
                 "--no-progress", *folders, *QUICK]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["forecasting"]) == {"bev", "cv", "ctrv"}
    model = load_model(out / "model.pt")
    assert model.uses_bev and not model.uses_map and model.bev_weights == "f" * 64
    with pytest.raises(ValueError, match="another map model's extractor"):
        model.check_bev("e" * 64)
    with pytest.raises(ValueError, match="live forecasting"):
        model.predict([make_frames(1, 3, "test")[0].agents[1]])
    # What the features buy the trained model: the same agents with every token masked.
    script = _script("score_forecasters")
    capsys.readouterr()
    assert script.main(["--data", str(dataset), "--bev-features", str(dataset / "bev-test"), str(out / "model.pt"),
                        "--mask-bev"]) == 0
    read_line, masked_line = capsys.readouterr().out.splitlines()
    read = float(read_line.split("minFDE ")[1].split()[0])
    masked = float(masked_line.split("minFDE ")[1].split(";")[0])
    difference = float(masked_line.split("read minus masked ")[1].split()[0])
    assert difference == pytest.approx(read - masked, abs=1.5e-3)
    # Scored again on another extractor's features: one line, exit 2.
    others = []
    for split in ("train", "val", "test"):
        ids = json.loads((dataset / f"bev-{split}" / "bev.json").read_text())["frame_ids"]
        folder = write_features(tmp_path / f"other-{split}", ids, coordinate_features(), fingerprint="e" * 64)
        others += ["--bev-features", str(folder)]
    capsys.readouterr()
    assert main(["train-forecast", "--map-source", "bev", "--data", str(dataset), "--out", str(out), "--resume",
                 "--no-progress", *others, *QUICK]) == 2
    err = capsys.readouterr().err
    assert "another map model's extractor" in err and "Traceback" not in err


def test_a_forecaster_starts_from_a_checkpoint_older_than_the_bev_fields(tmp_path):
    """A GT-map model saved before the BEV fields existed (its config lacks them) warm-starts the
    same forecaster: fields a checkpoint predates take their defaults, and the BEV fields say
    nothing about a model without BEV attention. A BEV model does not start a model without it."""
    torch.manual_seed(0)
    gt = build(TINY, 11, 30, use_map=True)
    older = {k: v for k, v in dataclasses.asdict(TINY).items() if k not in BEV_BRANCH_FIELDS}
    meta = {"model_config": older, "data_config": dataclasses.asdict(ForecastDataConfig()),
            "use_map": True, "map_source": "gt", "history_steps": 11, "future_steps": 30, "init_from": None}
    checkpoint.save(tmp_path / "gt.pt", {"meta": meta, "model": gt.state_dict()})
    other_points = dataclasses.replace(TINY, bev_ahead=(0.0, 10.0))
    for config in (TINY, other_points):
        model = build(config, 11, 30, use_map=True)
        model.load_state_dict(_initial_weights(tmp_path / "gt.pt", model))
        assert all(torch.equal(model.state_dict()[name], value) for name, value in gt.state_dict().items())
    with_bev = build(TINY, 11, 30, use_map=True, use_bev=True)
    checkpoint.save(tmp_path / "bev.pt", {"meta": {**meta, "model_config": dataclasses.asdict(TINY), "use_bev": True},
                                          "model": with_bev.state_dict()})
    with pytest.raises(ValueError, match="--init-from"):
        _initial_weights(tmp_path / "bev.pt", build(TINY, 11, 30, use_map=True))
