"""Live sensors for the closed loop: the synthetic sensors rendered around the ego.

The same sensor models as ``vmnbench generate`` (``sim/lidar.py``, ``sim/camera.py``)
render the scene at the ego's pose; the environment's map model (a trained
VectorMapNet) turns the frame into the predicted map the planner drives on.
"""
from __future__ import annotations

import numpy as np

from sim.camera import CameraView, rig
from sim.config import SensorConfig
from sim.gt_map import MapExtractor
from sim.lidar import BOX_INTENSITY, scan
from sim.raster import GroundRaster, SceneGeometry, to_local_boxes
from sim.scene import CLUTTER_COLOUR, VEHICLE_PALETTE
from sim.static_map import StaticMap
from vmn.types import Camera, Frame

VEHICLE_HEIGHT = 1.6  # m: highway-env vehicles have no height


class LivePerception:
    """``frame(pose, vehicles, frame_id, timestamp) -> Frame``: the sensors rendered at the ego."""

    def __init__(self, static: StaticMap, extractor: MapExtractor, sensors: SensorConfig, seed: int):
        self.static, self.extractor, self.sensors = static, extractor, sensors
        self.geometry = SceneGeometry(static)
        self.cameras = rig(sensors)
        self.views = [CameraView(k, e, sensors, sensors.raster_extent) for _, k, e in self.cameras] \
            if sensors.cameras else []
        self.rng = np.random.default_rng(seed)

    def frame(self, pose: np.ndarray, vehicles: np.ndarray, frame_id: str, timestamp: float) -> Frame:
        """The sensor frame at ``pose``; ``vehicles`` [V, 5] world x, y, heading, length, width."""
        raster = GroundRaster(self.geometry, pose[:2, 3], self.sensors.raster_extent,
                              self.sensors.raster_resolution)
        boxes_world = np.c_[vehicles[:, 0], vehicles[:, 1], np.zeros(len(vehicles)), vehicles[:, 2],
                            vehicles[:, 3], vehicles[:, 4], np.full(len(vehicles), VEHICLE_HEIGHT)]
        clutter = self.static.clutter
        if len(clutter):
            near = np.hypot(clutter[:, 0] - pose[0, 3], clutter[:, 1] - pose[1, 3]) < 80.0
            c = clutter[near]
            boxes_world = np.vstack([boxes_world, np.c_[c[:, 0], c[:, 1], np.zeros(len(c)), c[:, 2:6]]])
        boxes = to_local_boxes(boxes_world, pose)
        num_vehicles = len(vehicles)
        intensity = np.r_[np.full(num_vehicles, BOX_INTENSITY["vehicle"]),
                          np.full(len(boxes) - num_vehicles, BOX_INTENSITY["clutter"])]
        colours = np.vstack([VEHICLE_PALETTE[np.arange(num_vehicles) % len(VEHICLE_PALETTE)],
                             np.tile(CLUTTER_COLOUR, (len(boxes) - num_vehicles, 1))]).reshape(-1, 3)
        lidar = scan(raster, pose, boxes, intensity, self.sensors, self.rng) if self.sensors.lidar \
            else np.zeros((0, 4), np.float32)
        cameras = [Camera(name, view.render(raster, pose, boxes, colours, self.rng), k, e)
                   for (name, k, e), view in zip(self.cameras, self.views)]
        gt = self.extractor.extract(pose, frame_id)
        return Frame(frame_id, timestamp, cameras, lidar, pose, gt, [])
