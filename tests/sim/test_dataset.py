import hashlib
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.config import data_config
from sim.dataset import generate_dataset, scene_plan, write_shard
from sim.scene import assigned_layouts, stratified_layouts
from vmn.config import ConfigError
from vmn.datasets import open_dataset
from vmn.datasets.synthetic import SyntheticDataset


def _hashes(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*.npz"))}


@pytest.mark.slow
def test_manifest_records_config_seed_counts_and_checksums(quick_dataset):
    root, manifest = quick_dataset
    on_disk = json.loads((root / "manifest.json").read_text())
    assert on_disk["seed"] == 0 and on_disk["config"]["data"]["train_scenes"] == 2
    assert on_disk["vmnbench_version"]
    files = _hashes(root)
    listed = {s["file"]: s["sha256"] for split in on_disk["splits"].values() for s in split}
    assert listed == files
    assert sum(c["frames"] for c in on_disk["counts"].values()) == sum(
        s["frames"] for split in on_disk["splits"].values() for s in split) > 0


def test_splits_are_disjoint_by_scene(quick_dataset):
    root, manifest = quick_dataset
    scenes = {split: {s["scene_id"] for s in entries} for split, entries in manifest["splits"].items()}
    assert not (scenes["train"] & scenes["val"] or scenes["train"] & scenes["test"] or scenes["val"] & scenes["test"])
    for split in scenes:
        frames = open_dataset(root, split, sensors=False)
        assert {f.frame_id.split("/")[0] for f in frames} == scenes[split]


@pytest.mark.slow
def test_same_config_and_seed_give_identical_bytes_and_workers_do_not_matter(quick_dataset, quick, tmp_path):
    root, _ = quick_dataset
    generate_dataset(quick, tmp_path / "two", seed=0, workers=2)
    assert _hashes(tmp_path / "two") == _hashes(root)
    assert (tmp_path / "two" / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()


@pytest.mark.slow
def test_another_seed_gives_another_dataset(quick_dataset, quick, tmp_path):
    root, _ = quick_dataset
    small = {**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 0}}
    generate_dataset(small, tmp_path / "s1", seed=1)
    assert _hashes(tmp_path / "s1")["train/scene-0000.npz"] != _hashes(root)["train/scene-0000.npz"]


@pytest.mark.slow
def test_resume_after_a_killed_run_gives_the_same_dataset(quick_dataset, quick, tmp_path):
    root, _ = quick_dataset
    partial = tmp_path / "partial"
    shutil.copytree(root, partial)
    # A run killed mid-way: one shard finished, one half-written temporary file, no manifest.
    (partial / "manifest.json").unlink()
    (partial / "train" / "scene-0001.npz").unlink()
    (partial / "val" / "scene-0002.npz").rename(partial / "val" / "scene-0002.npz.tmp")
    (partial / "val" / "scene-0002.npz.tmp").write_bytes(b"half a zip")
    generate_dataset(quick, partial, seed=0)
    assert _hashes(partial) == _hashes(root)
    assert (partial / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()


@pytest.mark.slow
def test_a_test_split_alone_is_the_whole_datasets_and_completes_to_it(quick_dataset, quick, tmp_path):
    root, _ = quick_dataset
    alone = tmp_path / "test-only"
    manifest = generate_dataset(quick, alone, seed=0, splits=("test",))
    assert manifest["generated_splits"] == ["test"] and manifest["splits"]["train"] == []
    assert _hashes(alone) == {name: h for name, h in _hashes(root).items() if name.startswith("test/")}
    assert len(SyntheticDataset(alone, "test")) == len(SyntheticDataset(root, "test"))
    with pytest.raises(ValueError, match="train split was not generated"):
        SyntheticDataset(alone, "train")
    generate_dataset(quick, alone, seed=0)                     # the other splits added later
    assert (alone / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="splits: expected some of"):
        generate_dataset(quick, alone, seed=0, splits=("tset",))


@pytest.mark.slow
def test_killed_subprocess_then_resume(quick_dataset, quick, tmp_path):
    """Kill a real generating process after its first shard, resume, compare with the clean run.
    The process runs under the fixed dispatch, as `vmnbench` does, so it generates in itself
    (another process would spawn workers, without the patch: sim/dispatch.py)."""
    from sim import dispatch

    root, _ = quick_dataset
    out = tmp_path / "killed"
    code = ("import sim.dataset as d\n"
            "original = d.write_shard\n"
            "def once(*a, **k):\n    original(*a, **k)\n    raise SystemExit(9)\n"
            "d.write_shard = once\n"
            f"d.generate_dataset({quick!r}, {str(out)!r}, seed=0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=dispatch.fixed_environment())
    assert result.returncode == 9, result.stderr
    assert len(list(out.rglob("*.npz"))) == 1 and not (out / "manifest.json").exists()
    generate_dataset(quick, out, seed=0)
    assert _hashes(out) == _hashes(root)


@pytest.fixture(scope="module")
def foreign_shard(tmp_path_factory, quick):
    """A valid scene-0000 shard of another dataset (seed 1)."""
    out = tmp_path_factory.mktemp("seed1")
    generate_dataset({**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 0}},
                     out, seed=1)
    return (out / "train" / "scene-0000.npz").read_bytes()


@pytest.fixture(scope="module")
def other_config_shard(tmp_path_factory, quick):
    """scene-0000 of the same seed and another config: its meta names the same scene, so only
    the manifest's hash tells it from this dataset's."""
    out = tmp_path_factory.mktemp("longer")
    generate_dataset({**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 0,
                                        "duration_s": 7.0}}, out, seed=0)
    return (out / "train" / "scene-0000.npz").read_bytes()


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_generate_rebuilds_a_truncated_shard_in_place(quick_dataset, quick, tmp_path):
    """The reader's advice for a damaged shard is to run generate again; that used to end in a
    BadZipFile traceback and leave the shard damaged."""
    root, _ = quick_dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    _truncate(copy / "test" / "scene-0003.npz")
    with pytest.raises(ValueError, match="scene-0003.npz: damaged shard"):
        open_dataset(copy, "test")[0]
    manifest = generate_dataset(quick, copy, seed=0)
    assert list(manifest["rebuilt"]) == ["test/scene-0003.npz"]
    assert _hashes(copy) == _hashes(root)
    assert (copy / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()
    assert len(open_dataset(copy, "test")) == len(open_dataset(root, "test"))


@pytest.mark.slow
def test_generate_rebuilds_a_shard_of_another_dataset_in_place(quick_dataset, quick, other_config_shard, tmp_path):
    root, _ = quick_dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    (copy / "train" / "scene-0000.npz").write_bytes(other_config_shard)
    manifest = generate_dataset(quick, copy, seed=0)
    assert list(manifest["rebuilt"]) == ["train/scene-0000.npz"]
    assert _hashes(copy) == _hashes(root)
    assert (copy / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()
    assert generate_dataset(quick, copy, seed=0)["rebuilt"] == {}


@pytest.mark.slow
def test_generate_rebuilds_bad_shards_of_an_unfinished_run(quick_dataset, quick, foreign_shard, tmp_path):
    """No manifest yet, so no hash to hold a shard to: a shard that is no whole zip, or whose
    scene is not the one its name says, is rebuilt."""
    root, _ = quick_dataset
    partial = tmp_path / "partial"
    shutil.copytree(root, partial)
    (partial / "manifest.json").unlink()
    (partial / "train" / "scene-0000.npz").write_bytes(foreign_shard)                   # another seed's
    _truncate(partial / "train" / "scene-0001.npz")
    (partial / "val" / "scene-0002.npz").write_bytes((root / "test" / "scene-0003.npz").read_bytes())
    manifest = generate_dataset(quick, partial, seed=0)
    assert list(manifest["rebuilt"]) == ["train/scene-0000.npz", "train/scene-0001.npz", "val/scene-0002.npz"]
    assert _hashes(partial) == _hashes(root)
    assert (partial / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()


def test_the_shard_that_merges_refuses_a_damaged_scene_of_another_shard(quick_dataset, quick, tmp_path):
    root, _ = quick_dataset
    partial = tmp_path / "partial"
    shutil.copytree(root, partial)
    (partial / "manifest.json").unlink()
    _truncate(partial / "train" / "scene-0001.npz")                  # shard 1/2's scene
    with pytest.raises(ValueError, match="scene-0001.npz: damaged shard.*without --shard to rebuild it"):
        generate_dataset(quick, partial, seed=0, shard=(0, 2))
    assert not (partial / "manifest.json").exists()
    generate_dataset(quick, partial, seed=0)
    assert _hashes(partial) == _hashes(root)



    root, _ = quick_dataset
    other = {**quick, "data": {**quick["data"], "duration_s": 7.0}}
    with pytest.raises(ValueError, match="another config"):
        generate_dataset(other, root, seed=0)
    with pytest.raises(ValueError, match="another config"):
        generate_dataset(quick, root, seed=5)


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="unknown key"):
        generate_dataset({"data": {"scenes": 3}}, tmp_path)
    with pytest.raises(ValueError, match="layout"):
        generate_dataset({"data": {"layouts": ["moon"], "layout_weights": [1.0]}}, tmp_path)


@pytest.mark.slow
def test_classes_present_across_the_test_split_in_sensible_proportions(tmp_path, quick):
    config = {**quick, "data": {**quick["data"], "train_scenes": 0, "val_scenes": 0, "test_scenes": 4,
                                "layouts": ["proc_junction", "proc_road", "intersection", "roundabout"],
                                "layout_weights": [1.0, 1.0, 1.0, 1.0], "duration_s": 8.0},
              "sensors": {**quick["sensors"], "lidar": False, "cameras": False}}
    manifest = generate_dataset(config, tmp_path, seed=0)
    counts = manifest["counts"]["test"]["elements"]
    frames = manifest["counts"]["test"]["frames"]
    assert frames > 0
    per_frame = {label: counts.get(label, 0) / frames for label in ("ped_crossing", "divider", "boundary")}
    assert 0.05 <= per_frame["ped_crossing"] <= 4, per_frame
    assert 1.0 <= per_frame["divider"] <= 20, per_frame
    assert 1.0 <= per_frame["boundary"] <= 10, per_frame


def test_shards_are_written_deterministically(tmp_path):
    arrays = {"b": np.arange(5), "a": np.ones((2, 2), np.float32)}
    write_shard(tmp_path / "x.npz", arrays, compress=True)
    first = (tmp_path / "x.npz").read_bytes()
    write_shard(tmp_path / "x.npz", arrays, compress=True)
    assert (tmp_path / "x.npz").read_bytes() == first
    with np.load(tmp_path / "x.npz") as loaded:
        np.testing.assert_array_equal(loaded["b"], arrays["b"])
    assert not list(tmp_path.glob("*.tmp"))


def test_scene_plan_is_contiguous_per_split():
    plan = scene_plan(data_config({"data": {"train_scenes": 3, "val_scenes": 1, "test_scenes": 2}}))
    assert [p[0] for p in plan] == ["train"] * 3 + ["val"] + ["test"] * 2
    assert [p[1] for p in plan] == [f"scene-{i:04d}" for i in range(6)]


@settings(max_examples=60)
@given(st.lists(st.floats(0.1, 10.0), min_size=1, max_size=9), st.integers(0, 40))
def test_stratified_layouts_follow_the_weights_within_one_scene(weights, count):
    layouts = [f"layout-{i}" for i in range(len(weights))]
    chosen = stratified_layouts(layouts, weights, count)
    assert len(chosen) == count
    share = np.asarray(weights) / sum(weights)
    for layout, expected in zip(layouts, share * count):
        assert abs(chosen.count(layout) - expected) <= 1.0 + 1e-9
    assert stratified_layouts(["a", "b", "c"], [1, 1, 2], 4) == ["a", "b", "c", "c"]


def test_stratified_splits_take_their_layouts_and_train_scenes_do_not_change():
    base = {"train_scenes": 3, "val_scenes": 2, "test_scenes": 4, "layouts": ["highway", "proc_road"],
            "layout_weights": [1.0, 1.0]}
    assert assigned_layouts(data_config({"data": base})) == {}
    stratified = data_config({"data": {**base, "stratify_layouts": ["val", "test"]}})
    assert assigned_layouts(stratified) == {3: "highway", 4: "proc_road", 5: "highway", 6: "highway",
                                            7: "proc_road", 8: "proc_road"}
    with pytest.raises(ValueError, match="stratify_layouts"):
        data_config({"data": {**base, "stratify_layouts": ["dev"]}})


@pytest.mark.slow
def test_a_stratified_test_split_leaves_the_train_scenes_byte_identical(tmp_path, quick):
    config = {**quick, "data": {**quick["data"], "train_scenes": 1, "val_scenes": 0, "test_scenes": 2},
              "sensors": {**quick["sensors"], "lidar": False, "cameras": False}}
    plain = generate_dataset(config, tmp_path / "plain", seed=0)
    stratified = {**config, "data": {**config["data"], "stratify_layouts": ["test"]}}
    strat = generate_dataset(stratified, tmp_path / "stratified", seed=0)
    assert plain["splits"]["train"] == strat["splits"]["train"]
    wanted = stratified_layouts(quick["data"]["layouts"], quick["data"]["layout_weights"], 2)
    assert [shard["layout"] for shard in strat["splits"]["test"]] == wanted


@pytest.mark.slow
def test_a_scene_does_not_depend_on_the_scenes_its_process_made_before(make_scene):
    """highway-env's intersection-v0 sets IDMVehicle class attributes (jam distance, comfort
    accelerations) on reset, which changed the traffic of every later scene in the process: a
    dataset then depended on which worker made which scene."""
    from highway_env.vehicle.behavior import IDMVehicle

    before = {name: getattr(IDMVehicle, name) for name in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}
    first = make_scene("proc_road", index=3, sensors={"lidar": False, "cameras": False})
    make_scene("intersection", index=4, sensors={"lidar": False, "cameras": False})
    assert {name: getattr(IDMVehicle, name) for name in before} == before
    again = make_scene("proc_road", index=3, sensors={"lidar": False, "cameras": False})
    for key in first:
        np.testing.assert_array_equal(first[key], again[key], err_msg=key)


def _frame_and_inherited_files(data, i):
    frame = data[i]
    return frame, sum(hasattr(shard, "opened_by_the_parent") for shard, _, _ in data._open.values())


def test_forked_workers_read_the_frames_their_parent_has_open(quick_dataset):
    """The parent has the split's shards open when it forks. Reading them through the parent's
    files would share their offsets (a seek in one process moves the other's read), so each
    worker opens its own (the parent's are marked here), and reads every frame's bytes."""
    from vmn.datasets import open_dataset
    from vmn.parallel import forked_imap

    root, _ = quick_dataset
    frames = open_dataset(root, "train")
    expected = [frames[i] for i in range(len(frames))]
    for shard, _, _ in frames._open.values():
        shard.opened_by_the_parent = True
    got = list(forked_imap(_frame_and_inherited_files, frames, range(len(frames)), workers=2))
    assert len(got) == len(expected) > 1
    for a, (b, inherited) in zip(expected, got):
        assert inherited == 0
        assert a.frame_id == b.frame_id and a.gt_map.elements == b.gt_map.elements
        assert all(np.array_equal(x.image, y.image) for x, y in zip(a.cameras, b.cameras))
        assert np.array_equal(a.lidar, b.lidar)
