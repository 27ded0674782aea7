import numpy as np
import pytest
import shapely

from sim.config import LAYOUTS
from sim.gt_map import MapExtractor
from sim.roads import build_road
from sim.static_map import build_static_map
from vmn.types import Window


def _poses(static, count, rng):
    """Ego poses on lane centre lines, heading along the lane."""
    poses = []
    lines = static.centerlines
    for _ in range(count):
        line = lines[int(rng.integers(len(lines)))]
        k = int(rng.integers(len(line) - 1))
        d = line[k + 1] - line[k]
        yaw = np.arctan2(d[1], d[0])
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:2, 3] = line[k]
        poses.append(pose)
    return poses


@pytest.mark.slow
@pytest.mark.parametrize("layout", LAYOUTS)
def test_elements_inside_window_closed_crossings_no_duplicate_dividers(layout):
    rng = np.random.default_rng(4)
    scene = build_road(layout, rng)
    static = build_static_map(scene, rng, 6.0, 1.0, 0.0)
    window = Window()
    extractor = MapExtractor(static, window, simplify_tolerance=0.1)
    seen = set()
    for pose in _poses(static, 25, rng):
        vector_map = extractor.extract(pose, "scene-0000/000000")
        for element in vector_map.elements:
            seen.add(element.label)
            assert window.contains(element.points).all()
            if element.label == "ped_crossing":
                assert element.is_closed
        dividers = [shapely.LineString(e.points) for e in vector_map.of_class("divider")]
        for i, a in enumerate(dividers):
            for b in dividers[i + 1:]:
                # Two dividers painting the same edge would overlap along a stretch of > 2 m.
                overlap = a.buffer(0.2).intersection(b).length
                assert overlap < 2.0, f"duplicate dividers in {layout}"
    assert {"divider", "boundary", "centerline"} <= seen


def test_ground_truth_matches_the_world_geometry():
    """A divider of the ego frame, moved back to the world, lies on a world divider."""
    rng = np.random.default_rng(0)
    static = build_static_map(build_road("proc_road", rng), rng, 6.0, 1.0, 0.0)
    extractor = MapExtractor(static)
    world = shapely.MultiLineString([shapely.LineString(d) for d in static.dividers])
    for pose in _poses(static, 10, rng):
        for element in extractor.extract(pose, "s/0").of_class("divider"):
            back = element.points @ pose[:2, :2].T + pose[:2, 3]
            assert max(world.distance(shapely.Point(p)) for p in back) < 0.15


def test_empty_window_gives_an_empty_map():
    rng = np.random.default_rng(0)
    static = build_static_map(build_road("proc_junction", rng), rng, 6.0, 1.0, 0.0)
    pose = np.eye(4)
    pose[:2, 3] = [5000.0, 5000.0]
    assert MapExtractor(static).extract(pose, "s/0").elements == []
