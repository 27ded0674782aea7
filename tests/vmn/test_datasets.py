import json

import numpy as np
import pytest

from vmn.datasets import open_dataset
from vmn.types import AgentTrack, Frame


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from sim.dataset import generate_dataset, quick_config

    root = tmp_path_factory.mktemp("tiny")
    generate_dataset(quick_config(), root, seed=0)
    return root


@pytest.mark.slow
def test_frames_follow_the_contract(tiny):
    frames = open_dataset(tiny, "train")
    assert len(frames) > 0
    frame = frames[0]
    assert isinstance(frame, Frame)
    scene, index = frame.frame_id.split("/")
    assert scene.startswith("scene-") and len(index) == 6
    assert [c.name for c in frame.cameras] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                              "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    for camera in frame.cameras:
        assert camera.image.dtype == np.uint8 and camera.image.shape == (36, 64, 3)
    assert frame.lidar.dtype == np.float32 and frame.lidar.shape[1] == 4 and len(frame.lidar) > 1000
    assert frame.ego_pose.shape == (4, 4)
    window = frame.gt_map.window
    assert (window.xmin, window.xmax, window.ymin, window.ymax) == (-30, 30, -15, 15)
    for element in frame.gt_map.elements:
        assert window.contains(element.points).all()


def test_agents_cover_the_forecasting_horizon_and_include_the_ego(tiny):
    for frame in open_dataset(tiny, "test", sensors=False):
        ego = [a for a in frame.agents if a.track_id == "ego"]
        assert len(ego) == 1 and ego[0].agent_type == "ego"
        track = ego[0]
        assert isinstance(track, AgentTrack)
        assert track.timestamps[0] <= frame.timestamp - 1.0 + 1e-9
        assert track.timestamps[-1] >= frame.timestamp + 3.0 - 1e-9
        np.testing.assert_allclose(np.diff(track.timestamps), 0.1, atol=1e-9)
        now = int(np.argmin(np.abs(track.timestamps - frame.timestamp)))
        assert track.valid[now]
        # The ego track at the frame time is the ego pose.
        np.testing.assert_allclose([track.x[now], track.y[now]], frame.ego_pose[:2, 3], atol=1e-9)
        assert np.isclose(np.arctan2(frame.ego_pose[1, 0], frame.ego_pose[0, 0]), track.heading[now])
        types = {a.agent_type for a in frame.agents}
        assert types <= {"ego", "car", "van", "truck", "pedestrian"}
        ids = [a.track_id for a in frame.agents]
        assert len(ids) == len(set(ids))


def test_sensors_false_skips_images_and_lidar(tiny):
    fast = open_dataset(tiny, "train", sensors=False)
    full = open_dataset(tiny, "train")
    assert len(fast) == len(full)
    a, b = fast[1], full[1]
    assert a.cameras == [] and a.lidar.shape == (0, 4)
    assert a.gt_map.to_dict() == b.gt_map.to_dict() and np.array_equal(a.ego_pose, b.ego_pose)
    assert [t.track_id for t in a.agents] == [t.track_id for t in b.agents]


def test_sequence_protocol_and_scene_tracks(tiny):
    frames = open_dataset(tiny, "train", sensors=False)
    assert [f.frame_id for f in frames[0:2]] == frames.frame_ids[0:2]
    assert frames[-1].frame_id == frames.frame_ids[-1]
    with pytest.raises(IndexError):
        frames[len(frames)]
    tracks = frames.scene_tracks(0)
    assert tracks[0].track_id == "ego" and len(tracks[0].timestamps) > 50


def test_track_ids_are_stable_across_frames(tiny):
    frames = open_dataset(tiny, "train", sensors=False)
    a, b = frames[0], frames[1]
    shared = {t.track_id for t in a.agents} & {t.track_id for t in b.agents}
    assert shared
    for track_id in shared:
        ta = next(t for t in a.agents if t.track_id == track_id)
        tb = next(t for t in b.agents if t.track_id == track_id)
        both = np.intersect1d(ta.timestamps, tb.timestamps)
        ia, ib = np.searchsorted(ta.timestamps, both), np.searchsorted(tb.timestamps, both)
        np.testing.assert_array_equal(ta.x[ia], tb.x[ib])
        assert ta.length == tb.length and ta.agent_type == tb.agent_type


def test_clear_errors(tiny, tmp_path):
    # A synthetic dataset is neither an Argoverse 2 log nor a nuScenes root.
    with pytest.raises(FileNotFoundError, match="no LiDAR sweeps"):
        open_dataset(tiny, kind="av2")
    with pytest.raises(FileNotFoundError, match="no v1.0-"):
        open_dataset(tiny, kind="nuscenes")
    with pytest.raises(ValueError, match="unknown dataset kind"):
        open_dataset(tiny, kind="kitti")
    with pytest.raises(ValueError, match="split"):
        open_dataset(tiny, "training")
    with pytest.raises(ValueError, match="manifest"):
        open_dataset(tmp_path, "test")
    broken = tmp_path / "broken"
    broken.mkdir()
    manifest = json.loads((tiny / "manifest.json").read_text())
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="missing"):
        open_dataset(broken, "train")[0]


def test_a_damaged_shard_or_manifest_is_named_in_the_error(tiny, tmp_path):
    """A shard cut short (an interrupted copy) or a manifest that is not JSON: a clear error
    naming the file, not a zipfile or JSON traceback."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    shard = sorted((copy / "train").glob("*.npz"))[0]
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(ValueError, match=f"{shard.name}: damaged shard"):
        open_dataset(copy, "train")[0]
    (copy / "manifest.json").write_text((tiny / "manifest.json").read_text()[:100])
    with pytest.raises(ValueError, match="manifest.json: not a readable manifest"):
        open_dataset(copy, "train")
    (copy / "manifest.json").write_text("[]")
    with pytest.raises(ValueError, match="expected a JSON object"):
        open_dataset(copy, "train")


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    """Another dataset (seed 1) whose scene-0000 is a valid shard, just not ``tiny``'s."""
    from sim.dataset import generate_dataset, quick_config

    quick = quick_config()
    root = tmp_path_factory.mktemp("other")
    generate_dataset({**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 0}},
                     root, seed=1)
    return root


def _copy(tiny, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    return copy


@pytest.mark.slow
@pytest.mark.parametrize("sensors", [True, False])
def test_a_valid_shard_of_another_dataset_is_refused_in_one_line_naming_it(tiny, other, tmp_path, sensors):
    copy = _copy(tiny, tmp_path)
    shard = copy / "train" / "scene-0000.npz"
    shard.write_bytes((other / "train" / "scene-0000.npz").read_bytes())
    with pytest.raises(ValueError, match="scene-0000.npz: damaged shard or not this dataset's") as err:
        open_dataset(copy, "train", sensors=sensors)[0]
    assert "\n" not in str(err.value) and "vmnbench generate" in str(err.value)


def test_a_shard_changed_in_place_at_its_size_is_refused_even_where_no_member_is_read(tiny, tmp_path):
    """One byte flipped in the images: a sensor-free read never decompresses them, so only the
    hash can tell."""
    copy = _copy(tiny, tmp_path)
    shard = copy / "test" / "scene-0003.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="scene-0003.npz: damaged shard or not this dataset's.*sha256"):
        open_dataset(copy, "test", sensors=False)[0]


def test_a_shard_is_hashed_once_per_process_until_it_changes(tiny, tmp_path, monkeypatch):
    from vmn.datasets import synthetic

    copy = _copy(tiny, tmp_path)
    hashed = []
    original = synthetic._hash_file
    monkeypatch.setattr(synthetic, "_hash_file", lambda path: hashed.append(path.name) or original(path))
    frames = open_dataset(copy, "train", sensors=False)
    _ = [frames[i] for i in range(len(frames))]
    again = open_dataset(copy, "train", sensors=False)
    _ = [again[i] for i in range(len(again))]
    assert sorted(hashed) == ["scene-0000.npz", "scene-0001.npz"]
    shard = copy / "train" / "scene-0001.npz"
    shard.write_bytes(shard.read_bytes())                      # same bytes, a new modification time
    open_dataset(copy, "train", sensors=False)[len(again) - 1]
    assert sorted(hashed) == ["scene-0000.npz", "scene-0001.npz", "scene-0001.npz"]


def test_split_fingerprint_is_the_benchmarks_and_comes_from_the_bytes(tiny, other, tmp_path):
    import hashlib
    import json

    from vmn.datasets.synthetic import split_fingerprint

    def from_manifest(root, split):
        """The fingerprint as it was computed from the manifest's sha256s (baselines hold it)."""
        listed = json.loads((root / "manifest.json").read_text())["splits"][split]
        return hashlib.sha256(json.dumps(sorted(s["sha256"] for s in listed)).encode()).hexdigest()[:16]

    for split in ("train", "val", "test"):
        assert split_fingerprint(tiny, split) == from_manifest(tiny, split)
    assert split_fingerprint(tiny, "test") != split_fingerprint(tiny, "train")
    copy = _copy(tiny, tmp_path)
    (copy / "train" / "scene-0000.npz").write_bytes((other / "train" / "scene-0000.npz").read_bytes())
    assert from_manifest(copy, "train") == from_manifest(tiny, "train")    # the manifest alone cannot tell
    with pytest.raises(ValueError, match="scene-0000.npz: damaged shard or not this dataset's"):
        split_fingerprint(copy, "train")
    assert split_fingerprint(copy, "test") == split_fingerprint(tiny, "test")
