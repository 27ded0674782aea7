"""BEV features on disk (``predict-map --bev-out``), stage 3 (the generator on cached features)
and keypoint jitter."""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_model_helpers import tiny_model_config, tiny_train_config  # noqa: E402
from vmn.config import ConfigError  # noqa: E402
from vmn.model.bev_features import BevFeatureError, BevFeatures, BevFeatureWriter, position_key  # noqa: E402
from vmn.model.checkpoint import load_model  # noqa: E402
from vmn.model.generator import jitter_keypoints  # noqa: E402
from vmn.model.predict import predict_frames  # noqa: E402
from vmn.model.synthetic import toy_frames  # noqa: E402
from vmn.model.train import BEV_FEATURE_DIR, stage_of, train  # noqa: E402

torch.set_num_threads(1)
QUIET = dict(progress=False, log=lambda line: None)


@pytest.fixture(scope="module")
def frames():
    return toy_frames(3, seed=1, n_ground=3000)


@pytest.fixture(scope="module")
def trained(frames, tmp_path_factory):
    """A tiny LiDAR model after one epoch, and its training frames' features."""
    out = tmp_path_factory.mktemp("bev")
    train(tiny_model_config("lidar"), tiny_train_config(1), frames, [], out / "run", seed=0, **QUIET)
    model = load_model(out / "run" / "map.pt", inference={"detector": {"score_threshold": 0.0}})  # lines to compare
    writer = BevFeatureWriter(out / "features", model, len(frames), checkpoint_sha256="abc")
    maps = predict_frames(model, frames, batch_size=2, bev_writer=writer)
    writer.close()
    return out, model, maps


def test_exported_features_are_the_models_level_0_and_change_no_map(frames, trained):
    out, model, maps = trained
    again = predict_frames(model, frames, batch_size=2)
    assert sum(len(m.elements) for m in maps) > 0
    assert [[(e.label, e.points.tolist(), e.score) for e in m.elements] for m in maps] == \
        [[(e.label, e.points.tolist(), e.score) for e in m.elements] for m in again]
    features = BevFeatures(out / "features")
    with torch.no_grad():
        expected = model.bev(model.encoder(list(frames)))[0]                  # [3, C, H, W]
    stored = features.features([f.frame_id for f in frames])
    assert stored.shape == expected.shape and stored.dtype == torch.float32
    assert torch.equal(stored, expected.half().float())
    card = json.loads((out / "features" / "bev.json").read_text())
    assert card["frame_ids"] == [f.frame_id for f in frames] and card["dtype"] == "float16"
    assert card["checkpoint_sha256"] == "abc"
    assert not list((out / "features").glob("*.partial"))
    features.check_model(model)


def test_damaged_missing_foreign_and_non_finite_features_are_refused(frames, trained, tmp_path):
    out, model, _ = trained
    with pytest.raises(BevFeatureError, match="no BEV feature files"):
        BevFeatures(tmp_path)
    with pytest.raises(BevFeatureError, match="no BEV features for frame nope"):
        BevFeatures(out / "features").features(["nope"])
    other = load_model(out / "run" / "map.pt")
    with torch.no_grad():
        next(other.bev.parameters()).add_(1.0)
    with pytest.raises(BevFeatureError, match="another model's BEV extractor"):
        BevFeatures(out / "features").check_model(other)
    for damage in ("truncate", "nan", "card"):
        folder = tmp_path / damage
        folder.mkdir()
        array = np.load(out / "features" / "bev.npy")
        card = json.loads((out / "features" / "bev.json").read_text())
        np.save(folder / "bev.npy", array)
        if damage == "truncate":
            (folder / "bev.npy").write_bytes((folder / "bev.npy").read_bytes()[:1000])
        elif damage == "nan":
            array[1, 0, 0, 0] = np.nan
            np.save(folder / "bev.npy", array)
        else:
            card["frame_ids"] = card["frame_ids"][:2]
        (folder / "bev.json").write_text(json.dumps(card))
        if damage == "nan":
            with pytest.raises(BevFeatureError, match="not finite"):
                BevFeatures(folder).features([f.frame_id for f in frames])
        else:
            with pytest.raises(BevFeatureError, match="unreadable|its card says"):
                BevFeatures(folder)


def test_a_writer_refuses_a_short_or_overfull_shard(frames, trained, tmp_path):
    _, model, _ = trained
    writer = BevFeatureWriter(tmp_path, model, 2)
    shape = (1, *writer.shape)
    writer.add(["a"], np.zeros(shape, np.float16))
    with pytest.raises(ValueError, match="1 of 2 frames written"):
        writer.close()
    writer.add(["b"], np.zeros(shape, np.float16))
    with pytest.raises(ValueError, match="do not fit"):
        writer.add(["c"], np.zeros(shape, np.float16))
    writer.close()
    assert BevFeatures(tmp_path).features(["a", "b"]).abs().sum() == 0


def test_stage_3_trains_the_generator_alone_on_cached_features(frames, trained, tmp_path):
    out, model, _ = trained
    start = out / "run" / "map.pt"
    config = dataclasses.replace(tiny_train_config(0, generator_epochs=2), batch_size=2)   # the export's batches
    summary = train(tiny_model_config("lidar"), config, frames, [], tmp_path / "gen", init_from=start,
                    bev_features=BevFeatures(out / "features"), **QUIET)
    assert [r["stage"] for r in summary["history"]] == [3, 3]
    assert all(np.isfinite(r["train"]["gen"]) for r in summary["history"])
    a, b = torch.load(start, weights_only=True)["model"], torch.load(tmp_path / "gen" / "map.pt",
                                                                       weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("generator."))
    assert not all(torch.equal(a[k], b[k]) for k in a if k.startswith("generator."))
    with pytest.raises(BevFeatureError, match="another model's BEV extractor"):
        train(tiny_model_config("lidar"), tiny_train_config(1, generator_epochs=1), frames, [], tmp_path / "after",
              seed=1, bev_features=BevFeatures(out / "features"), **QUIET)   # another stage 1: another extractor


def test_stage_3_without_features_writes_its_own_and_trains_as_with_them(frames, trained, tmp_path):
    out, _, _ = trained
    start = out / "run" / "map.pt"
    config = dataclasses.replace(tiny_train_config(0, generator_epochs=2), batch_size=2)
    given = train(tiny_model_config("lidar"), config, frames, [], tmp_path / "given", init_from=start,
                  bev_features=BevFeatures(out / "features"), **QUIET)
    own = train(tiny_model_config("lidar"), config, frames, [], tmp_path / "own", init_from=start, **QUIET)
    ids = [f.frame_id for f in frames]
    written = tmp_path / "own" / BEV_FEATURE_DIR
    keys = [position_key(i, frame_id) for i, frame_id in enumerate(ids)]
    assert torch.equal(BevFeatures(written).features(keys), BevFeatures(out / "features").features(ids))
    assert [r["train"] for r in own["history"]] == [r["train"] for r in given["history"]]
    a, b = (torch.load(run / "map.pt", weights_only=True)["model"] for run in (tmp_path / "given", tmp_path / "own"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    stamp = (written / "bev.npy").stat().st_mtime_ns
    (tmp_path / "own" / "map.pt").unlink()
    again = train(tiny_model_config("lidar"), dataclasses.replace(config, generator_epochs=3), frames, [],
                  tmp_path / "own", init_from=start, resume=True, **QUIET)   # one more epoch, same extractor
    assert len(again["history"]) == 3 and (written / "bev.npy").stat().st_mtime_ns == stamp


def test_stage_3_writes_its_own_features_for_datasets_that_repeat_frame_ids(frames, trained, tmp_path):
    """Datasets joined with --extra-data name their frames alike (scene-0000/000000 in each):
    the features stage 3 writes are filed by position, so both copies train."""
    out, _, _ = trained
    twice = [*frames, *frames]
    config = dataclasses.replace(tiny_train_config(0, generator_epochs=1), batch_size=2)
    summary = train(tiny_model_config("lidar"), config, twice, [], tmp_path / "run", init_from=out / "run" / "map.pt",
                    **QUIET)
    assert summary["complete"] and len(BevFeatures(tmp_path / "run" / BEV_FEATURE_DIR).rows) == len(twice)


def test_stage_3_loss_is_stage_1s_generator_loss_on_the_same_features(frames, trained):
    """In eval mode (no noise, no dropout) stage 3's loss on cached features equals the generator
    term of the full forward pass, up to the features' float16 rounding."""
    out, model, _ = trained
    model.eval()
    batch = model.encoder(list(frames))
    features = BevFeatures(out / "features").features([f.frame_id for f in frames])
    with torch.no_grad():
        cached = model.generation_loss(features, batch.targets).item()
        full = model(batch, 1)[1]["gen"]
    assert cached == pytest.approx(full, rel=1e-3)


def test_stages_follow_the_schedule():
    config = tiny_train_config(2, finetune_epochs=1, generator_epochs=2)
    assert [stage_of(config, e) for e in range(5)] == [1, 1, 2, 3, 3]


def test_keypoint_jitter_is_larger_along_the_long_axis_and_stays_in_the_window():
    torch.manual_seed(0)
    size = (60.0, 30.0)
    horizontal = torch.tensor([[[0.2, 0.5], [0.8, 0.52]]]).repeat(4000, 1, 1)   # 36 m along x
    vertical = torch.tensor([[[0.5, 0.1], [0.51, 0.9]]]).repeat(4000, 1, 1)     # 24 m along y
    for boxes, along_axis in ((horizontal, 0), (vertical, 1)):
        noisy = jitter_keypoints(boxes, (1.5, 0.5), size)
        error = (noisy - boxes) * torch.tensor(size)                             # metres
        std = error.flatten(0, 1).std(0)
        assert std[along_axis] == pytest.approx(1.5, rel=0.05)
        assert std[1 - along_axis] == pytest.approx(0.5, rel=0.05)
    edge = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    assert ((jitter_keypoints(edge, (5.0, 5.0), size) >= 0) & (jitter_keypoints(edge, (5.0, 5.0), size) <= 1)).all()
    assert torch.equal(jitter_keypoints(horizontal, (0.0, 0.0), size), horizontal)


def test_keypoint_noise_must_be_two_non_negative_metres():
    config = tiny_model_config("lidar")
    for bad in ((-1.0, 0.0), (1.0,), (float("nan"), 0.0)):
        with pytest.raises(ConfigError, match="keypoint_noise"):
            dataclasses.replace(config, generator=dataclasses.replace(config.generator, keypoint_noise=bad))
    with pytest.raises(ConfigError, match="generator_epochs"):
        tiny_train_config(0, generator_epochs=-1)


@pytest.mark.slow
def test_cli_exports_features_and_refuses_a_damaged_folder(frames, trained, tmp_path, monkeypatch, capsys):
    from eval import cli

    out, _, _ = trained
    monkeypatch.setattr("vmn.datasets.open_dataset", lambda root, split="test", kind="synthetic": frames,
                        raising=False)
    assert cli.main(["predict-map", "--checkpoint", str(out / "run" / "map.pt"), "--data", str(tmp_path),
                     "--out", str(tmp_path / "maps.jsonl"), "--bev-out", str(tmp_path / "bev"),
                     "--shard", "1/2"]) == 0
    card = json.loads((tmp_path / "bev" / "bev.shard-1-of-2.json").read_text())
    assert card["frame_ids"] == [frames[1].frame_id]
    (tmp_path / "bev" / "bev.shard-1-of-2.npy").write_bytes(b"not an array")
    capsys.readouterr()
    config = str(Path(__file__).resolve().parents[2] / "configs" / "quick.toml")
    train_map = ["train-map", "--config", config, "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--bev-features", str(tmp_path / "bev"), "--no-progress"]
    assert cli.main(train_map) == 2
    assert "only stage 3 reads it" in capsys.readouterr().err
    assert cli.main([*train_map, "--set", "map_train.epochs=0", "--set", "map_train.generator_epochs=1"]) == 2
    assert "unreadable BEV features" in capsys.readouterr().err
