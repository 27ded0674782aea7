"""nuScenes adapters on a tiny nuScenes-format dataset written by the test itself."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuscenes.nuscenes")

from eval.cli import main  # noqa: E402
from forecasting.datasets.nuscenes import FORECAST_SETTINGS, forecast_splits  # noqa: E402
from forecasting.map_sources import GroundTruthMap  # noqa: E402
from forecasting.samples import ForecastDataConfig, extract_samples  # noqa: E402
from vmn.datasets.nuscenes import open_nuscenes, scene_frames, scene_tracks  # noqa: E402
from vmn.types import LABELS  # noqa: E402

VERSION = "v1.0-mini"
LOCATION = "singapore-onenorth"
YAW = np.deg2rad(30.0)                       # the road and the ego heading, in the global frame
ORIGIN = np.array([300.0, 400.0])
LANE_WIDTH = 3.5
SPEED = 5.0                                  # m/s of the ego along the road
CROSSING_AHEAD = 15.0                        # m from the first ego pose to the crossing's near edge


def along(s, t):
    """Global point at distance s along the road and t to its left."""
    direction = np.array([np.cos(YAW), np.sin(YAW)])
    left = np.array([-np.sin(YAW), np.cos(YAW)])
    return ORIGIN + s * direction + t * left


def quaternion(yaw):
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def write_map(root: Path):
    nodes, polygons, lines = [], [], []

    def node(point):
        nodes.append({"token": f"n{len(nodes)}", "x": float(point[0]), "y": float(point[1])})
        return nodes[-1]["token"]

    def polygon(points):
        polygons.append({"token": f"p{len(polygons)}", "exterior_node_tokens": [node(p) for p in points],
                         "holes": []})
        return polygons[-1]["token"]

    def line(points):
        lines.append({"token": f"l{len(lines)}", "node_tokens": [node(p) for p in points]})
        return lines[-1]["token"]

    half = 1.5 * LANE_WIDTH
    road = polygon([along(-40, -half), along(80, -half), along(80, half), along(-40, half)])
    lanes = [{"token": f"lane{k}", "polygon_token": polygon([along(-40, t0), along(80, t0), along(80, t0 + LANE_WIDTH),
                                                             along(-40, t0 + LANE_WIDTH)]),
              "lane_type": "CAR", "from_edge_line_token": None, "to_edge_line_token": None,
              "left_lane_divider_segments": [], "right_lane_divider_segments": []}
             for k, t0 in enumerate((-half, -half + LANE_WIDTH, -half + 2 * LANE_WIDTH))]
    dividers = [{"token": f"div{k}", "line_token": line([along(-40, t), along(80, t)]), "lane_divider_segments": []}
                for k, t in enumerate((-LANE_WIDTH / 2, LANE_WIDTH / 2))]
    crossing = polygon([along(CROSSING_AHEAD, -half), along(CROSSING_AHEAD + 4, -half),
                        along(CROSSING_AHEAD + 4, half), along(CROSSING_AHEAD, half)])
    arclines = {lane["token"]: [{"start_pose": [*along(-40, -LANE_WIDTH + k * LANE_WIDTH), float(YAW)],
                                 "end_pose": [*along(80, -LANE_WIDTH + k * LANE_WIDTH), float(YAW)],
                                 "shape": "LSR", "radius": 999.999, "segment_length": [0.0, 120.0, 0.0]}]
                for k, lane in enumerate(lanes)}
    expansion = {
        "version": "1.3", "canvas_edge": [1585.6, 2025.0], "node": nodes, "polygon": polygons, "line": lines,
        "drivable_area": [{"token": "da0", "polygon_tokens": [road]}],
        "road_segment": [{"token": "rs0", "polygon_token": road, "is_intersection": False,
                          "drivable_area_token": "da0"}],
        "road_block": [], "lane": lanes, "walkway": [], "stop_line": [], "carpark_area": [],
        "ped_crossing": [{"token": "pc0", "polygon_token": crossing, "road_segment_token": "rs0"}],
        "road_divider": [], "lane_divider": dividers, "traffic_light": [],
        "arcline_path_3": arclines, "connectivity": {}, "lane_connector": [],
    }
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(expansion))


# Keyframe intervals of the forecasting scenes, in microseconds: nuScenes keyframes are 0.5 s
# apart give or take a few tens of milliseconds.
JITTERED = (500_000, 530_000, 480_000, 510_000, 470_000, 520_000, 490_000, 500_000, 540_000, 460_000, 500_000)
CAR_SPEED = 8.0                              # m/s of the annotated car, one lane to the left
LATE_FROM = 6                                # keyframe from which a second car is annotated


def write_tables(root: Path, scenes=(("scene-0001", 3),), version=VERSION, intervals=None, sensor_files=True):
    """A nuScenes tables folder: each scene (name, keyframes) on the same road, the ego at SPEED, an
    annotated car at CAR_SPEED (token ``inst-car`` in the first scene), a second car from keyframe
    LATE_FROM on, a barrier (a category no track reads); ``intervals``: keyframe spacing (us)."""
    from PIL import Image

    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    tables["category"] = [{"token": "cat-car", "name": "vehicle.car", "description": ""},
                          {"token": "cat-barrier", "name": "movable_object.barrier", "description": ""}]
    tables["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    tables["sensor"] = [{"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                        {"token": "s-cam", "channel": "CAM_FRONT", "modality": "camera"}]
    # LIDAR_TOP is turned 90 degrees about z, as in nuScenes.
    tables["calibrated_sensor"] = [
        {"token": "cs-lidar", "sensor_token": "s-lidar", "translation": [0.9, 0.0, 1.8],
         "rotation": quaternion(np.pi / 2), "camera_intrinsic": []},
        {"token": "cs-cam", "sensor_token": "s-cam", "translation": [1.7, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[200, 0, 80], [0, 200, 45], [0, 0, 1]]}]
    tables["log"] = [{"token": "log0", "logfile": "", "vehicle": "", "date_captured": "", "location": LOCATION}]
    tables["map"] = [{"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior", "filename": ""}]
    if sensor_files:
        (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
        (root / "samples" / "CAM_FRONT").mkdir(parents=True)
    lidar_sensor = np.array([[0.0, -10.0, -1.8, 200.0, 0.0], [2.0, 0.0, -1.8, 10.0, 1.0]], dtype=np.float32)
    for index, (name, num_samples) in enumerate(scenes):
        p = "" if index == 0 else f"{name}-"         # token prefix: the first scene keeps the plain tokens
        gaps = intervals[:num_samples - 1] if intervals else [500_000] * (num_samples - 1)
        stamps = 1_000_000 + 100_000_000 * index + np.r_[0, np.cumsum(gaps)].astype(int)
        agents = {f"{p}inst-car": ("cat-car", range(num_samples), lambda t: along(10.0 + CAR_SPEED * t, LANE_WIDTH)),
                  f"{p}inst-late": ("cat-car", range(LATE_FROM, num_samples),
                                    lambda t: along(5.0 + SPEED * t, -LANE_WIDTH)),
                  f"{p}inst-barrier": ("cat-barrier", range(num_samples), lambda t: along(20.0, -5.0))}
        for instance, (category, steps, _) in agents.items():
            if len(steps):
                tables["instance"].append({"token": instance, "category_token": category, "nbr_annotations": len(steps),
                                           "first_annotation_token": f"{instance}-ann{steps[0]}",
                                           "last_annotation_token": f"{instance}-ann{steps[-1]}"})
        for k, timestamp in enumerate(int(t) for t in stamps):
            seconds = (timestamp - stamps[0]) * 1e-6
            ego_xy = along(SPEED * seconds, 0.0)
            tables["ego_pose"].append({"token": f"{p}ep{k}", "timestamp": timestamp, "rotation": quaternion(YAW),
                                       "translation": [float(ego_xy[0]), float(ego_xy[1]), 0.0]})
            tables["sample"].append({"token": f"{p}sample{k}", "timestamp": timestamp, "scene_token": f"{p}scene",
                                     "prev": f"{p}sample{k - 1}" if k else "",
                                     "next": f"{p}sample{k + 1}" if k + 1 < num_samples else ""})
            lidar_file = f"samples/LIDAR_TOP/{p}sweep{k}.pcd.bin"
            camera_file = f"samples/CAM_FRONT/{p}image{k}.jpg"
            if sensor_files:
                lidar_sensor.tofile(root / lidar_file)
                Image.fromarray(np.full((90, 160, 3), 120, dtype=np.uint8)).save(root / camera_file)
            for channel, calibration, filename in (("LIDAR_TOP", "cs-lidar", lidar_file),
                                                   ("CAM_FRONT", "cs-cam", camera_file)):
                tables["sample_data"].append({
                    "token": f"{p}sd-{channel}-{k}", "sample_token": f"{p}sample{k}", "ego_pose_token": f"{p}ep{k}",
                    "calibrated_sensor_token": calibration, "timestamp": timestamp, "fileformat": filename[-3:],
                    "is_key_frame": True, "height": 90, "width": 160, "filename": filename, "prev": "", "next": ""})
            for instance, (_, steps, position) in agents.items():
                if k not in steps:
                    continue
                xy = position(seconds)
                tables["sample_annotation"].append({
                    "token": f"{instance}-ann{k}", "sample_token": f"{p}sample{k}", "instance_token": instance,
                    "visibility_token": "4", "attribute_tokens": [], "translation": [float(xy[0]), float(xy[1]), 1.0],
                    "size": [1.9, 4.6, 1.6], "rotation": quaternion(YAW),
                    "prev": f"{instance}-ann{k - 1}" if k > steps[0] else "",
                    "next": f"{instance}-ann{k + 1}" if k < steps[-1] else "", "num_lidar_pts": 10,
                    "num_radar_pts": 0})
        tables["scene"].append({"token": f"{p}scene", "name": name, "description": "", "log_token": "log0",
                                "nbr_samples": num_samples, "first_sample_token": f"{p}sample0",
                                "last_sample_token": f"{p}sample{num_samples - 1}"})
    (root / version).mkdir()
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records))


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    write_map(root)
    write_tables(root)
    return open_nuscenes(root, VERSION)


def test_map_conversion_round_trips(nusc):
    frames = scene_frames(nusc, "scene-0001", classes=("ped_crossing", "divider", "boundary", "centerline"))
    assert [f.frame_id for f in frames] == ["scene-0001/000000", "scene-0001/000001", "scene-0001/000002"]
    first = frames[0].gt_map
    counts = {c: len(first.of_class(c)) for c in ("ped_crossing", "divider", "boundary", "centerline")}
    # The road outline leaves the window at both ends: its two long sides remain.
    assert counts == {"ped_crossing": 1, "divider": 2, "boundary": 2, "centerline": 3}
    # In the ego frame the road runs along x: dividers at y = +-1.75, the crossing 15-19 m ahead.
    ys = sorted(float(np.mean(d.points[:, 1])) for d in first.of_class("divider"))
    np.testing.assert_allclose(ys, [-1.75, 1.75], atol=1e-6)
    (crossing,) = first.of_class("ped_crossing")
    assert crossing.is_closed
    np.testing.assert_allclose([crossing.points[:, 0].min(), crossing.points[:, 0].max()], [15, 19], atol=1e-6)
    sides = sorted(float(np.mean(b.points[:, 1])) for b in first.of_class("boundary"))
    np.testing.assert_allclose(sides, [-5.25, 5.25], atol=1e-6)
    for side in first.of_class("boundary"):
        np.testing.assert_allclose(sorted(side.points[[0, -1], 0]), [-30.0, 30.0])  # clipped to the window
    # The next keyframe is 2.5 m further along: the crossing comes 2.5 m closer.
    (later,) = frames[1].gt_map.of_class("ped_crossing")
    assert later.points[:, 0].min() == pytest.approx(12.5, abs=1e-6)


def test_sensors_move_into_the_ego_frame(nusc):
    frame = scene_frames(nusc, "scene-0001")[0]
    # Sensor point (0, -10, -1.8) under a 90 degree turn and a (0.9, 0, 1.8) offset lands 10.9 m ahead on the ground.
    np.testing.assert_allclose(frame.lidar[0, :3], [10.9, 0.0, 0.0], atol=1e-5)
    assert frame.lidar[0, 3] == pytest.approx(200 / 255)
    (camera,) = frame.cameras
    assert camera.name == "CAM_FRONT" and camera.image.shape == (90, 160, 3)
    forward = camera.extrinsics[:3, :3] @ np.array([0.0, 0.0, 1.0])  # camera z looks along ego x
    np.testing.assert_allclose(forward, [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(frame.ego_pose[:2, 3], along(0, 0))


def test_tracks_from_annotations(nusc):
    tracks = {t.track_id: t for t in scene_tracks(nusc, "scene-0001")}
    car, ego = tracks["inst-car"], tracks["ego"]
    assert car.agent_type == "car" and car.valid.all() and car.length == pytest.approx(4.6)
    np.testing.assert_allclose(np.diff(car.timestamps), 0.5)
    np.testing.assert_allclose(car.speed, 8.0)
    np.testing.assert_allclose(car.heading, YAW)
    np.testing.assert_allclose(ego.speed, SPEED)


def test_bad_input(nusc, tmp_path):
    with pytest.raises(ValueError, match="no scene named"):
        scene_frames(nusc, "scene-9999")
    with pytest.raises(FileNotFoundError, match="no v1.0-trainval"):
        open_nuscenes(tmp_path)


def test_open_dataset_reads_the_fixture(nusc):
    from vmn.datasets import open_dataset

    frames = open_dataset(nusc.dataroot, split="all", kind="nuscenes", sensors=False)
    assert len(frames) == 3 and frames[0].cameras == [] and len(frames[0].lidar) == 0
    with pytest.raises(ValueError, match="unknown nuScenes split"):
        open_dataset(nusc.dataroot, split="nope", kind="nuscenes")


# ---- forecasting: the paper's protocol on the keyframes ------------------------------------------

# Official trainval scenes: 0001, 0002 and 0004 are in the devkit's train split, 0003 in val and
# 0077 in test (which a trainval root does not have: left out).
FORECAST_SCENES = tuple((name, 12) for name in ("scene-0001", "scene-0002", "scene-0003", "scene-0004", "scene-0077"))
QUICK = ["--no-progress", "--set", "forecast_train.epochs=1", "--set", "forecast_train.num_threads=1",
         "--set", "forecast_model.d_model=32", "--set", "forecast_model.feedforward=64",
         "--set", "forecast_model.motion_layers=1", "--set", "forecast_model.map_layers=1",
         "--set", "forecast_model.num_regions=3", "--set", "forecast_model.proposals_per_region=2",
         "--set", "forecast_model.num_modes=3"]
PAPER = ForecastDataConfig(dt=0.5, history_steps=3, future_steps=6, train_offsets_steps=(0,))


@pytest.fixture(scope="module")
def forecast_root(tmp_path_factory):
    """A trainval root of tables and a map only (no sensor file), keyframes 0.5 s apart with jitter."""
    root = tmp_path_factory.mktemp("nuscenes-forecast")
    write_map(root)
    write_tables(root, FORECAST_SCENES, version="v1.0-trainval", intervals=JITTERED, sensor_files=False)
    return root


@pytest.fixture(scope="module")
def forecast_frames(forecast_root):
    return forecast_splits(forecast_root)


def test_forecast_splits_follow_the_devkit_splits(forecast_frames):
    scenes = {split: sorted({f.frame_id.split("/")[0] for f in frames}) for split, frames in forecast_frames.items()}
    # val: every 10th official train scene by name, from the first; the official val scenes test.
    assert scenes == {"train": ["scene-0002", "scene-0004"], "val": ["scene-0001"], "test": ["scene-0003"]}
    assert [len(frames) for frames in forecast_frames.values()] == [24, 12, 12]
    frame = forecast_frames["test"][0]
    assert frame.cameras == [] and len(frame.lidar) == 0           # no sensor file is read
    assert {e.label for e in frame.gt_map.elements} == set(LABELS)  # the source cuts to the protocol


def test_forecast_samples_are_the_annotated_keyframes(forecast_frames):
    test = forecast_frames["test"]
    times = np.array([f.timestamp for f in test])
    assert np.ptp(np.diff(times)) > 0.05                           # jittered, as in nuScenes
    samples = extract_samples(test, GroundTruthMap(), PAPER)
    # 1 s of history (2 of 3 steps observed suffice) and a full 3 s future: keyframes 1 to 5 of 12.
    # The late car's future never fits in the scene, and the barrier is no agent.
    assert [(s.frame_id, s.track_id) for s in samples] == [(f"scene-0003/{k:06d}", "scene-0003-inst-car")
                                                           for k in range(1, 6)]
    for k, sample in zip(range(1, 6), samples):
        # The future is the annotated positions at the next six keyframes, not an interpolation.
        np.testing.assert_allclose(sample.future[:, 0], CAR_SPEED * (times[k + 1:k + 7] - times[k]), atol=1e-6)
        np.testing.assert_allclose(sample.future[:, 1], 0.0, atol=1e-6)
        np.testing.assert_allclose(sample.future_timestamps, times[k] + 0.5 * np.arange(1, 7))
        assert sample.history_valid.tolist() == [k >= 2, True, True]
        observed = sample.history_valid
        np.testing.assert_allclose(sample.history[observed, 0],
                                   CAR_SPEED * (times[max(k - 2, 0):k + 1] - times[k]), atol=1e-6)
        # One neighbour, the ego, one lane to the right and behind; the late car is not there yet.
        assert sample.neighbors.shape[0] == 1
        np.testing.assert_allclose(sample.neighbors[0, -1, :2],
                                   [-10.0 - (CAR_SPEED - SPEED) * (times[k] - times[0]), -LANE_WIDTH], atol=1e-6)
        assert sample.map.elements


def test_forecast_steps_must_be_keyframes(forecast_root, tmp_path):
    with pytest.raises(ValueError, match=r"nuScenes annotations are 2 Hz keyframes.*forecast_data\.dt=0\.5"):
        forecast_splits(forecast_root, dt=0.1)
    with pytest.raises(ValueError, match="repeats an earlier keyframe"):
        forecast_splits(forecast_root, train_offsets_steps=(0, 1, 2))
    with pytest.raises(FileNotFoundError, match="no such folder"):
        forecast_splits(tmp_path / "missing")
    (tmp_path / "v1.0-test").mkdir()
    with pytest.raises(FileNotFoundError, match="v1.0-test, which has no annotations"):
        forecast_splits(tmp_path)


def test_forecast_splits_of_the_mini_tables(tmp_path):
    # mini_train: scene-0061, scene-0553; mini_val: scene-0103. A root with v1.0-trainval too reads that one.
    write_map(tmp_path)
    write_tables(tmp_path, (("scene-0553", 3), ("scene-0103", 3), ("scene-0061", 3)), sensor_files=False)
    splits = forecast_splits(tmp_path)
    scenes = {split: sorted({f.frame_id.split("/")[0] for f in frames}) for split, frames in splits.items()}
    assert scenes == {"train": ["scene-0553"], "val": ["scene-0061"], "test": ["scene-0103"]}
    with pytest.raises(ValueError, match="forecasting reads v1.0-trainval or v1.0-mini"):
        forecast_splits(tmp_path, version="v1.0-test")


def test_forecast_splits_need_official_scenes(nusc):
    # The first fixture is v1.0-mini with scene-0001, in neither mini_train nor mini_val.
    with pytest.raises(ValueError, match="two scenes of the devkit's 'mini_train' split.*found 0 and 0"):
        forecast_splits(nusc.dataroot)


def test_train_forecast_on_nuscenes(forecast_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-forecast", "--kind", "nuscenes", "--data", str(forecast_root), "--map-source", "gt",
                 "--out", str(out), *FORECAST_SETTINGS.split(), *QUICK]) == 0
    assert "samples: 10 train, 5 val, 5 test" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test_data"] == {"root": str(forecast_root), "kind": "nuscenes"}
    assert set(metrics["forecasting"]) == {"gt", "cv", "ctrv"}
    assert all(math.isfinite(m["minFDE"]) and m["samples"] == 5 for m in metrics["forecasting"].values())
    records = [json.loads(line) for line in (out / "forecasts-test.jsonl").read_text().splitlines()]
    assert {r["frame_id"] for r in records} == {f"scene-0003/{k:06d}" for k in range(1, 6)}
    # The suite's 10 Hz default steps are refused with the settings to use, in one line.
    assert main(["train-forecast", "--kind", "nuscenes", "--data", str(forecast_root), "--map-source", "none",
                 "--out", str(tmp_path / "default"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip()
    assert FORECAST_SETTINGS in error and "\n" not in error


@pytest.mark.slow
def test_the_devkit_import_stays_lazy():
    code = ("import sys, vmn.datasets.nuscenes, vmn.datasets, forecasting.datasets.nuscenes, "
            "eval.commands.train_forecast; "
            "assert not [m for m in sys.modules if m.split('.')[0] == 'nuscenes'], 'nuscenes imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])
