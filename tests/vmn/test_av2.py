"""Argoverse 2 adapters on the real sample files (skipped when VMN_AV2_SAMPLE is unset)."""
import os
from pathlib import Path

import numpy as np
import pytest
import shapely

from vmn.datasets.av2 import (annotation_tracks, find_map_archive, load_city_map, log_frames, scenario_frames,
                              scenario_tracks)

SAMPLE = os.environ.get("VMN_AV2_SAMPLE")
pytestmark = pytest.mark.skipif(not SAMPLE, reason="VMN_AV2_SAMPLE is not set")
CLASSES = ("ped_crossing", "divider", "boundary", "centerline")


def sensor_logs():
    root = Path(SAMPLE)
    return sorted(root.glob("sensor/val/*")) + sorted(root.glob("sensor_dataset_logs/*"))


@pytest.fixture(scope="module")
def frames():
    return {log.name: log_frames(log, classes=CLASSES) for log in sensor_logs()}


def test_every_sweep_converts_with_polylines_inside_the_window(frames):
    assert sum(len(f) for f in frames.values()) == 3  # the sample's three sweeps
    for log_frames_ in frames.values():
        for frame in log_frames_:
            counts = {c: len(frame.gt_map.of_class(c)) for c in CLASSES}
            assert counts["divider"] >= 5 and counts["boundary"] >= 2 and counts["ped_crossing"] >= 2, counts
            assert counts["centerline"] >= counts["divider"]
            window = frame.gt_map.window
            for element in frame.gt_map.elements:
                assert window.contains(element.points).all()
            for crossing in frame.gt_map.of_class("ped_crossing"):
                assert crossing.is_closed
            assert frame.frame_id.split("/")[1].isdigit() and frame.lidar.shape[1] == 4


def ground_returns(points):
    """Returns within 15 cm of the lowest return of their 2 m cell."""
    cell = np.floor(points[:, :2] / 2).astype(np.int64)
    key = cell[:, 0] * 100_000 + cell[:, 1]
    order = np.argsort(key)
    unique, start = np.unique(key[order], return_index=True)
    lowest = np.minimum.reduceat(points[order, 2], start)[np.searchsorted(unique, key)]
    return points[:, 2] - lowest < 0.15


def test_paint_in_the_lidar_lies_on_dividers_and_crossings(frames):
    # In log adcf7d18 the paint shows in the intensities: bright ground returns
    # (intensity >= 0.3) fall on the converted dividers and crossings.
    (frame,) = frames["adcf7d18-0510-35b0-a2fa-b4cea13a6d76"]
    points = frame.lidar.astype(np.float64)
    bright = frame.gt_map.window.contains(points[:, :2]) & ground_returns(points) & (points[:, 3] >= 0.3)
    painted = shapely.MultiLineString([e.points for e in frame.gt_map.elements
                                       if e.label in ("divider", "ped_crossing")])
    near = shapely.distance(shapely.points(points[bright, :2]), painted) < 0.5
    assert bright.sum() > 50
    assert near.mean() >= 0.85
    # A map shifted by 2 m sideways does not line up: the check can fail.
    shifted = shapely.affinity.translate(painted, yoff=2.0)
    assert (shapely.distance(shapely.points(points[bright, :2]), shifted) < 0.5).mean() < 0.5


def test_moving_vehicles_drive_on_the_drivable_area():
    for log in sensor_logs():
        city_map = load_city_map(find_map_archive(log))
        tracks = [t for t in annotation_tracks(log) if t.agent_type in ("car", "truck", "bus")]
        moving = np.concatenate([np.c_[t.x, t.y][t.valid & (t.speed > 3.0)] for t in tracks])
        assert len(moving) > 100
        inside = shapely.contains_xy(city_map.drivable_area, moving[:, 0], moving[:, 1])
        assert inside.mean() >= 0.9, log.name


def test_av2_and_plain_readers_agree():
    pytest.importorskip("av2.map.map_api")
    for log in sensor_logs():
        archive = find_map_archive(log)
        plain, devkit = load_city_map(archive, "plain"), load_city_map(archive, "av2")
        for label in CLASSES:
            a, b = plain.elements(label), devkit.elements(label)
            assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b)), label


def test_scenario_tracks_have_full_windows_on_the_map():
    (scenario,) = sorted(Path(SAMPLE).glob("forecasting_scenarios/*"))
    tracks, focal = scenario_tracks(scenario)
    assert focal == "138951"
    by_id = {t.track_id: t for t in tracks}
    assert {"ego", focal} <= set(by_id)
    focal_track = by_id[focal]
    assert len(focal_track.timestamps) == 110 and focal_track.valid.all()
    np.testing.assert_allclose(np.diff(focal_track.timestamps), 0.1, atol=1e-6)
    city_map = load_city_map(find_map_archive(scenario))
    assert shapely.contains_xy(city_map.drivable_area, focal_track.x, focal_track.y).mean() >= 0.95
    (frame,) = scenario_frames(scenario, viewpoint="av")
    assert frame.gt_map.of_class("divider") and frame.agents is not None
    ego = by_id["ego"]
    np.testing.assert_allclose(frame.ego_pose[:2, 3], [ego.x[49], ego.y[49]])
    (focal_frame,) = scenario_frames(scenario)   # the default viewpoint: the focal track
    np.testing.assert_allclose(focal_frame.ego_pose[:2, 3], [focal_track.x[49], focal_track.y[49]])


def test_missing_files_are_reported(tmp_path):
    with pytest.raises(FileNotFoundError, match="log_map_archive"):
        find_map_archive(tmp_path)
    with pytest.raises(FileNotFoundError, match="no LiDAR sweeps"):
        log_frames(tmp_path)


def test_open_dataset_reads_a_log():
    from vmn.datasets import open_dataset

    (log,) = [p for p in sensor_logs() if p.name.startswith("7fab")]
    frames = open_dataset(log, kind="av2", sensors=False)
    assert len(frames) == 2 and len(frames[0].lidar) == 0 and frames[0].gt_map.elements


def test_camera_images_join_their_sweep_with_the_logs_calibration(tmp_path):
    """The sample has no images: link a log, add one ring camera image 20 ms after its first
    sweep and one 0.4 s later, and read the sweeps back."""
    from PIL import Image

    from vmn.datasets.av2 import CAMERA_SYNC_NS, camera_rig

    log = sensor_logs()[0]
    copy = tmp_path / log.name
    copy.mkdir()
    for item in log.iterdir():
        if item.name != "sensors":
            (copy / item.name).symlink_to(item)
    (copy / "sensors").mkdir()
    (copy / "sensors" / "lidar").symlink_to(log / "sensors" / "lidar")
    assert camera_rig(copy) == {}
    first = int(sorted((log / "sensors" / "lidar").glob("*.feather"))[0].stem)
    folder = copy / "sensors" / "cameras" / "ring_front_center"
    folder.mkdir(parents=True)
    pixels = np.zeros((20, 16, 3), np.uint8)
    pixels[:, :, 0] = 200
    Image.fromarray(pixels).save(folder / f"{first + 20_000_000}.jpg")
    Image.fromarray(pixels).save(folder / f"{first + 8 * CAMERA_SYNC_NS}.jpg")
    frames = log_frames(copy)
    (camera,) = frames[0].cameras
    assert camera.name == "ring_front_center" and camera.image.shape == (20, 16, 3)
    assert abs(int(camera.image[..., 0].mean()) - 200) <= 3
    np.testing.assert_allclose(camera.intrinsics[[0, 1], [0, 1]], 1776.0414843455)
    # Camera z (optical axis) points forward, camera y down, as the suite's cameras do.
    np.testing.assert_allclose(camera.extrinsics[:3, 2], [1.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(camera.extrinsics[:3, 1], [0.0, 0.0, -1.0], atol=0.01)
    assert all(not f.cameras for f in frames[1:] if abs(int(f.frame_id.split("/")[1]) - first) > 2 * CAMERA_SYNC_NS)
    (folder.parent / "unknown_camera").mkdir()
    Image.fromarray(pixels).save(folder.parent / "unknown_camera" / f"{first}.jpg")
    with pytest.raises(ValueError, match="unknown_camera.*no calibration"):
        camera_rig(copy)
