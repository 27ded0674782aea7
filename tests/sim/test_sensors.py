import json

import numpy as np
import pytest
import shapely

from sim.camera import RIG, rig
from sim.config import SensorConfig
from sim.lidar import CURB_INTENSITY, INTENSITY
from sim.raster import CURB_HEIGHT
from sim.static_map import StaticMap
from sim.viz import project
from vmn.types import VectorMap


def _frames(arrays):
    meta = json.loads(bytes(arrays["meta"]).decode())
    for k, gt in enumerate(meta["gt_maps"]):
        lidar = None
        if f"lidar_xyz_{k:03d}" in arrays:
            lidar = np.concatenate([arrays[f"lidar_xyz_{k:03d}"] / 100.0,
                                    arrays[f"lidar_i_{k:03d}"][:, None] / 255.0], axis=1)
        yield k, VectorMap.from_dict(gt), lidar, arrays.get(f"images_{k:03d}")


def _painted(vector_map):
    parts = [shapely.LineString(e.points) for e in vector_map.elements if e.label in ("divider", "boundary")]
    parts += [shapely.Polygon(e.points) for e in vector_map.elements if e.label == "ped_crossing"]
    return shapely.GeometryCollection(parts)


@pytest.fixture(scope="module", params=["proc_junction", "proc_road", "roundabout"])
def scene(request, make_scene):
    return make_scene(request.param, sensors={"image_width": 320, "image_height": 180})


@pytest.mark.slow
def test_high_intensity_ground_returns_lie_on_paint(scene):
    near, total = 0, 0
    for _, vector_map, lidar, _ in _frames(scene):
        window = vector_map.window
        bright = lidar[(lidar[:, 3] > 0.6) & (np.abs(lidar[:, 2]) < 0.1)]
        bright = bright[window.contains(bright[:, :2].astype(np.float64))]
        painted = _painted(vector_map)
        distance = shapely.distance(painted, shapely.points(bright[:, :2]))
        near += int((distance <= 0.5).sum())
        total += len(bright)
    assert total > 100
    assert near / total >= 0.9, f"only {near / total:.1%} of bright returns within 0.5 m of paint"


def test_curb_returns_lie_near_boundaries(scene):
    near, total = 0, 0
    for _, vector_map, lidar, _ in _frames(scene):
        curb = lidar[(np.abs(lidar[:, 3] - CURB_INTENSITY) < 0.05) & (lidar[:, 2] > 0.02)
                     & (lidar[:, 2] < CURB_HEIGHT - 0.02)]
        curb = curb[vector_map.window.contains(curb[:, :2].astype(np.float64))]
        boundaries = shapely.MultiLineString([shapely.LineString(e.points) for e in vector_map.of_class("boundary")])
        near += int((shapely.distance(boundaries, shapely.points(curb[:, :2])) <= 0.5).sum())
        total += len(curb)
    assert total > 50
    assert near / total >= 0.9


def test_lidar_intensity_levels_by_surface(scene):
    lidar = next(_frames(scene))[2]
    ground = lidar[np.abs(lidar[:, 2]) < 0.1]
    # Asphalt dominates the road surface returns and is dark; verge returns are medium.
    assert np.median(ground[:, 3]) < 0.2
    verge = lidar[np.abs(lidar[:, 2] - CURB_HEIGHT) < 0.08]
    assert abs(np.median(verge[:, 3]) - INTENSITY[0]) < 0.06


def test_dividers_project_onto_bright_pixels(scene):
    cfg = SensorConfig(image_width=320, image_height=180)
    on_bright, off_line, total = 0, 0, 0
    for k, vector_map, _, images in _frames(scene):
        for c, (name, intrinsics, extrinsics) in enumerate(rig(cfg)):
            image = images[c].astype(np.float64).mean(axis=2)
            for element in vector_map.of_class("divider"):
                # Sample the painted dashes of solid and dashed lines alike: within 12 m, 0.1 m apart.
                dense = _dense(element.points)
                dense = dense[np.linalg.norm(dense - extrinsics[:2, 3], axis=1) < 12.0]
                if not len(dense):
                    continue
                uv, ok = project(np.concatenate([dense, np.zeros((len(dense), 1))], axis=1), intrinsics, extrinsics)
                inside = ok & (uv[:, 0] >= 1) & (uv[:, 0] < cfg.image_width - 1) & (uv[:, 1] >= 1) \
                    & (uv[:, 1] < cfg.image_height - 1)
                for u, v in uv[inside].astype(int):
                    total += 1
                    on_bright += image[v - 1:v + 2, u - 1:u + 2].max() > 170
                    shifted = min(v + 15, cfg.image_height - 2)  # control: the same column, 15 px lower
                    off_line += image[shifted - 1:shifted + 2, u - 1:u + 2].max() > 170
    assert total > 200
    # Dashed lines are painted on 3 m of every 4.33 m (69 %); occluders hide some more.
    assert on_bright / total > 0.6, f"{on_bright / total:.1%} of divider samples on bright pixels"
    assert off_line / total < 0.2


def _dense(points, step=0.1):
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    t = np.arange(0, arc[-1], step)
    return np.stack([np.interp(t, arc, points[:, 0]), np.interp(t, arc, points[:, 1])], axis=1)


def test_rig_layout_and_calibration():
    cameras = rig(SensorConfig())
    assert [c[0] for c in cameras] == [r[0] for r in RIG]
    for name, intrinsics, extrinsics in cameras:
        rotation = extrinsics[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) > 0
        assert rotation[2, 1] == pytest.approx(-1.0)  # camera y points down
    front = cameras[0][2]
    np.testing.assert_allclose(front[:3, 2], [1, 0, 0], atol=1e-12)  # CAM_FRONT looks along ego x


@pytest.mark.slow
def test_static_map_is_saved_with_the_scene(make_scene):
    arrays = make_scene("proc_junction", sensors={"lidar": False, "cameras": False})
    static = StaticMap.from_arrays(arrays)
    assert static.crossings and static.dividers and len(static.paint)
    assert not any(k.startswith(("images_", "lidar_")) for k in arrays)
