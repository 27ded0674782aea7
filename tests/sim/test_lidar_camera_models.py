import numpy as np
import pytest

from sim.camera import CameraView, perturb, rig
from sim.config import SensorConfig
from sim.lidar import INTENSITY, scan
from sim.raster import ASPHALT, CURB, OFF_ROAD, PAINT, GroundRaster, SceneGeometry, ray_box
from sim.static_map import StaticMap

CFG = SensorConfig(lidar_azimuths=360, lidar_dropout=0.0, lidar_range_noise=0.0, image_width=96, image_height=54)


def _flat_world(stripe_y=None):
    """A 40 m wide asphalt road along x (y in [-20, 20]) with an optional paint stripe at y = stripe_y."""
    road = np.array([[-200, -20], [200, -20], [200, 20], [-200, 20], [-200, -20]], dtype=float)
    paint = np.zeros((0, 4, 2))
    if stripe_y is not None:
        paint = np.array([[[-200, stripe_y - 0.1], [200, stripe_y - 0.1], [200, stripe_y + 0.1],
                           [-200, stripe_y + 0.1]]])
    return SceneGeometry(StaticMap(surfaces=[road], boundaries=[road], paint=paint))


def test_raster_classes():
    raster = GroundRaster(_flat_world(stripe_y=5.0), np.zeros(2), 30.0, 0.1)
    classes = raster.lookup(np.array([[0.0, 0.0], [3.0, 5.0], [0.0, 25.0], [100.0, 0.0], [0.0, 20.1],
                                      [0.0, -20.15], [0.0, 19.9]]))
    assert list(classes) == [ASPHALT, PAINT, OFF_ROAD, 255, CURB, CURB, ASPHALT]


def test_lidar_occlusion_and_ground():
    geometry = _flat_world()
    pose = np.eye(4)
    raster = GroundRaster(geometry, np.zeros(2), 51.2, 0.1)
    box = np.array([[10.0, 0.0, 0.0, 0.0, 4.0, 2.0, 1.5]])
    points = scan(raster, pose, box, np.array([0.5]), CFG, np.random.default_rng(0))
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    distance = np.hypot(points[:, 0], points[:, 1])
    behind = (np.abs(azimuth) < 3.0) & (distance > 12.5)
    assert not behind.any(), "returns behind the box: no occlusion"
    on_box = (np.abs(azimuth) < 3.0) & (np.abs(points[:, 0] - 8.0) < 0.05)
    assert on_box.sum() > 5 and np.allclose(points[on_box, 3], 0.5, atol=0.041)
    ground = points[distance > 5]
    ground = ground[np.abs(ground[:, 1]) < 15]
    np.testing.assert_allclose(ground[np.abs(ground[:, 2]) < 1e-3][:, 3], INTENSITY[ASPHALT], atol=0.041)


def test_lidar_noise_and_dropout_knobs():
    geometry = _flat_world()
    raster = GroundRaster(geometry, np.zeros(2), 51.2, 0.1)
    clean = scan(raster, np.eye(4), np.zeros((0, 7)), np.zeros(0), CFG, np.random.default_rng(0))
    noisy_cfg = SensorConfig(lidar_azimuths=360, lidar_dropout=0.3, lidar_range_noise=0.05)
    noisy = scan(raster, np.eye(4), np.zeros((0, 7)), np.zeros(0), noisy_cfg, np.random.default_rng(0))
    assert 0.6 < len(noisy) / len(clean) < 0.8
    road = clean[np.abs(clean[:, 1]) < 15]
    assert np.abs(road[:, 2]).max() < 1e-4  # a flat road without noise returns z = 0 exactly
    assert np.abs(noisy[np.abs(noisy[:, 1]) < 15][:, 2]).std() > 0.001


def test_ray_box_hits_the_near_face():
    t, face = ray_box(np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0, 0]]),
                      np.array([10.0, 0.0, 0.0, 0.0, 4.0, 2.0, 2.0]))
    assert t[0] == pytest.approx(8.0) and face[0] == 0
    assert np.isinf(t[1]) and np.isinf(t[2])


def test_camera_sees_paint_where_the_map_puts_it():
    geometry = _flat_world(stripe_y=2.0)
    raster = GroundRaster(geometry, np.zeros(2), 51.2, 0.1)
    name, intrinsics, extrinsics = rig(CFG)[0]
    view = CameraView(intrinsics, extrinsics, SensorConfig(image_width=96, image_height=54, camera_noise=0.0),
                      51.2)
    image = view.render(raster, np.eye(4), np.zeros((0, 7)), np.zeros((0, 3)), np.random.default_rng(0))
    grey = image.astype(float).mean(axis=2)
    # The stripe 2 m to the left at 8 m ahead, projected with the camera's own calibration.
    p = (np.array([8.0, 2.0, 0.0]) - extrinsics[:3, 3]) @ extrinsics[:3, :3]
    u, v = (intrinsics @ p)[:2] / p[2]
    assert grey[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].max() > 170
    q = (np.array([8.0, -2.0, 0.0]) - extrinsics[:3, 3]) @ extrinsics[:3, :3]
    u, v = (intrinsics @ q)[:2] / q[2]
    assert grey[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].max() < 120
    assert grey[:5].mean() > 120  # sky at the top


def test_extrinsic_noise_perturbs_reported_calibration_only_when_asked():
    _, _, extrinsics = rig(CFG)[0]
    same = perturb(extrinsics, SensorConfig(), np.random.default_rng(0))
    assert same is extrinsics
    noisy = perturb(extrinsics, SensorConfig(extrinsic_rot_noise_deg=1.0, extrinsic_trans_noise_m=0.05),
                    np.random.default_rng(0))
    rotation = noisy[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert 0 < np.linalg.norm(noisy - extrinsics) < 0.2


def test_lidar_sees_a_long_truck_right_beside_the_sensor():
    raster = GroundRaster(_flat_world(), np.zeros(2), 51.2, 0.1)
    truck = np.array([[1.0, -3.5, 0.0, 0.0, 12.0, 2.5, 3.4]])  # its bounding circle contains the sensor
    points = scan(raster, np.eye(4), truck, np.array([0.5]), CFG, np.random.default_rng(0))
    side = points[(np.abs(points[:, 1] + 2.25) < 0.05) & (np.abs(points[:, 0] - 1.0) < 6.0)]
    assert len(side) > 50
    hidden = (points[:, 1] < -5.0) & (np.abs(points[:, 0] - 1.0) < 4.0)  # behind the truck's near side
    assert not hidden.any()
