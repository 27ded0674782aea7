"""Argoverse 2 adapters on the real sample files (those tests skip when VMN_AV2_SAMPLE is
unset), and the divider rule of the map conversion on hand-made maps."""
import json
import os
from pathlib import Path

import numpy as np
import pytest
import shapely

from forecasting.datasets.av2 import scenario_frames, scenario_tracks
from vmn.datasets import av2_map
from vmn.datasets.av2 import annotation_tracks, log_frames
from vmn.datasets.av2_map import find_map_archive, load_city_map, map_at_pose

SAMPLE = os.environ.get("VMN_AV2_SAMPLE")
needs_sample = pytest.mark.skipif(not SAMPLE, reason="VMN_AV2_SAMPLE is not set")
CLASSES = ("ped_crossing", "divider", "boundary", "centerline")


def sensor_logs():
    root = Path(SAMPLE)
    return sorted(root.glob("sensor/val/*")) + sorted(root.glob("sensor_dataset_logs/*"))


@pytest.fixture(scope="module")
def frames():
    return {log.name: log_frames(log, classes=CLASSES) for log in sensor_logs()}


@needs_sample
def test_every_sweep_converts_with_polylines_inside_the_window(frames):
    assert sum(len(f) for f in frames.values()) == 3  # the sample's three sweeps
    for log_frames_ in frames.values():
        for frame in log_frames_:
            counts = {c: len(frame.gt_map.of_class(c)) for c in CLASSES}
            assert counts["divider"] >= 4 and counts["boundary"] >= 2 and counts["ped_crossing"] >= 2, counts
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


@needs_sample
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


@needs_sample
def test_moving_vehicles_drive_on_the_drivable_area():
    for log in sensor_logs():
        city_map = load_city_map(find_map_archive(log))
        tracks = [t for t in annotation_tracks(log) if t.agent_type in ("car", "truck", "bus")]
        moving = np.concatenate([np.c_[t.x, t.y][t.valid & (t.speed > 3.0)] for t in tracks])
        assert len(moving) > 100
        inside = shapely.contains_xy(city_map.drivable_area, moving[:, 0], moving[:, 1])
        assert inside.mean() >= 0.9, log.name


@needs_sample
def test_av2_and_plain_readers_agree():
    pytest.importorskip("av2.map.map_api")
    for log in sensor_logs():
        archive = find_map_archive(log)
        plain, devkit = load_city_map(archive, "plain"), load_city_map(archive, "av2")
        for label in CLASSES:
            a, b = plain.elements(label), devkit.elements(label)
            assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b)), label


@needs_sample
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


@needs_sample
def test_open_dataset_reads_a_log():
    from vmn.datasets import open_dataset

    (log,) = [p for p in sensor_logs() if p.name.startswith("7fab")]
    frames = open_dataset(log, kind="av2", sensors=False)
    assert len(frames) == 2 and len(frames[0].lidar) == 0 and frames[0].gt_map.elements


@needs_sample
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


# --- Dividers: pieces joined into whole lines, repeats dropped (module docstring, rule 4) ---

#: Dividers in each sample sweep's window; with each lane segment's boundary its own divider: 7 / 7 / 16.
SAMPLE_DIVIDERS = {"7fab2350-7eaf-3b7e-a39d-6937a4c1bede": [4, 4], "adcf7d18-0510-35b0-a2fa-b4cea13a6d76": [5]}
SAMPLE_PIECES = {"7fab2350-7eaf-3b7e-a39d-6937a4c1bede": [7, 7], "adcf7d18-0510-35b0-a2fa-b4cea13a6d76": [16]}


def segments(lines) -> list:
    """Every segment of ``lines`` as an unordered pair of centimetre-rounded points."""
    return [frozenset((tuple(p), tuple(q))) for line in lines for p, q in zip(np.round(line, 2)[:-1],
                                                                                np.round(line, 2)[1:])]


def sample_archives():
    return [find_map_archive(p) for p in [*sensor_logs(), *sorted(Path(SAMPLE).glob("forecasting_scenarios/*"))]]


@needs_sample
def test_sample_dividers_are_whole_lines_without_repeats(frames, monkeypatch):
    counts = {log: [len(f.gt_map.of_class("divider")) for f in fs] for log, fs in frames.items()}
    assert counts == SAMPLE_DIVIDERS
    joined = {a: load_city_map(a).divider for a in sample_archives()}
    for archive, dividers in joined.items():
        # No repeated paint: a boundary two lane segments share is drawn once.
        assert len(set(segments(dividers))) == len(segments(dividers)), archive
        # Where two divider ends still meet, the line would turn back there (two lines touching).
        ends = [(i, side) for i in range(len(dividers)) for side in (0, 1)]
        for n, (i, side_i) in enumerate(ends):
            for j, side_j in ends[n + 1:]:
                a, b = dividers[i][-side_i], dividers[j][-side_j]
                if i != j and np.hypot(*(a - b)) <= av2_map.JOIN_TOLERANCE:
                    assert av2_map._turn(dividers[i], side_i, dividers[j], side_j) > av2_map.MAX_JOIN_TURN
    # Unjoined, the same paint is cut into one divider per lane-segment boundary.
    monkeypatch.setattr(av2_map, "_connect_dividers", lambda pieces, two_way: pieces)
    pieces = {a: load_city_map(a).divider for a in joined}
    for archive in joined:
        assert set(segments(pieces[archive])) == set(segments(joined[archive]))
        assert len(pieces[archive]) > len(joined[archive])
    counts = {log.name: [len(map_at_pose(load_city_map(find_map_archive(log)), f.ego_pose, f.frame_id,
                                         classes=("divider",)).elements) for f in frames[log.name]]
              for log in sensor_logs()}
    assert counts == SAMPLE_PIECES


def city_dividers(tmp_path, boundaries) -> list[np.ndarray]:
    """The dividers of a hand-made map archive: one lane segment per painted boundary
    (its other boundary unpainted, far away), inside a 200 m square of drivable area."""
    def points(line):
        return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in line]

    far = [[-90.0, -90.0], [-89.0, -90.0]]
    lanes = {str(n): {"left_lane_boundary": points(line), "left_lane_mark_type": "SOLID_WHITE",
                      "right_lane_boundary": points(far), "right_lane_mark_type": "NONE"}
             for n, line in enumerate(boundaries)}
    square = [[-100, -100], [100, -100], [100, 100], [-100, 100]]
    archive = tmp_path / "log_map_archive_test.json"
    archive.write_text(json.dumps({"pedestrian_crossings": {}, "lane_segments": lanes,
                                   "drivable_areas": {"0": {"area_boundary": points(square)}}}))
    return load_city_map(archive).divider


def test_pieces_meeting_end_to_start_become_one_divider(tmp_path):
    (line,) = city_dividers(tmp_path, [[[0, 0], [10, 0]], [[10, 0], [20, 0.5], [30, 0.5]]])
    np.testing.assert_allclose(line, [[0, 0], [10, 0], [20, 0.5], [30, 0.5]])   # the junction point once
    # Listed the other way round, the line still runs the lanes' way.
    (line,) = city_dividers(tmp_path, [[[10, 0], [20, 0.5]], [[0, 0], [10, 0]]])
    np.testing.assert_allclose(line, [[0, 0], [10, 0], [20, 0.5]])
    # In a frame's window it is one element.
    city_map = av2_map.CityMap([], [line], [], [], shapely.Polygon())
    (element,) = map_at_pose(city_map, np.eye(4), "f", classes=("divider",)).elements
    assert len(element.points) == 3


def test_a_reversed_duplicate_is_dropped_and_joins_by_either_end(tmp_path):
    # A centre line stored by the lanes on both sides: eastbound [0, 10] and [10, 20],
    # westbound (reversed) [10, 0] and [20, 10]. Kept once per piece, the pieces join although
    # the kept ones point different ways.
    east_1, east_2 = [[0, 0], [10, 0]], [[10, 0], [20, 0]]
    west_1, west_2 = east_1[::-1], east_2[::-1]
    (line,) = city_dividers(tmp_path, [east_1, west_2, west_1, east_2])
    np.testing.assert_allclose(line, [[0, 0], [10, 0], [20, 0]])
    (line,) = city_dividers(tmp_path, [east_1, east_1[::-1]])   # a reversed duplicate alone
    np.testing.assert_allclose(line, east_1)


def test_only_continuing_pieces_join(tmp_path):
    # One-way pieces join end to start only: two that end at the same point stay two.
    assert len(city_dividers(tmp_path, [[[0, 0], [10, 0]], [[20, 0], [10, 0]]])) == 2
    # Within the tolerance (0.1 m) ends meet; 0.3 m apart they do not.
    assert len(city_dividers(tmp_path, [[[0, 0], [10, 0]], [[10.05, 0], [20, 0]]])) == 1
    assert len(city_dividers(tmp_path, [[[0, 0], [10, 0]], [[10.3, 0], [20, 0]]])) == 2
    # A line that would turn back (a median's tip) is two lines.
    assert len(city_dividers(tmp_path, [[[0, 0], [10, 0]], [[10, 0], [0, 1]]])) == 2
    # At a fork the straightest continuation joins; the branch starts there.
    lines = city_dividers(tmp_path, [[[0, 0], [10, 0]], [[10, 0], [20, 3]], [[10, 0], [20, 0]]])
    assert sorted(len(line) for line in lines) == [2, 3]
    np.testing.assert_allclose(max(lines, key=len), [[0, 0], [10, 0], [20, 0]])
    # A ring of pieces (a hexagon: each junction turns by 60 degrees) closes.
    corners = 10 * np.c_[np.cos(np.arange(7) * np.pi / 3), np.sin(np.arange(7) * np.pi / 3)]
    (line,) = city_dividers(tmp_path, [corners[k:k + 2] for k in range(6)])
    assert len(line) == 7 and np.array_equal(line[0], line[-1])
