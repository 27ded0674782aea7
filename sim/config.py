"""The ``[data]`` and ``[sensors]`` tables: what `vmnbench generate` builds and how it senses it.

The dataclass defaults are the ``default`` preset (CPU training of a small
VectorMapNet); ``configs/quick.toml`` shrinks them for tests, ``configs/paper.toml``
grows the sensors to nuScenes sizes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from vmn.config import from_dict

STOCK_LAYOUTS = ("highway", "merge", "roundabout", "intersection", "racetrack", "exit")
PROCEDURAL_LAYOUTS = ("proc_road", "proc_junction", "proc_roundabout")
LAYOUTS = STOCK_LAYOUTS + PROCEDURAL_LAYOUTS


@dataclass
class DataConfig:
    """Scenes, traffic and keyframes.

    Scene counts are per split; a scene is one shard (one file) and never spans two splits.
    """

    train_scenes: int = 120
    val_scenes: int = 12
    test_scenes: int = 24
    #: layouts drawn per scene with ``layout_weights`` (procedural ones dominate)
    layouts: list[str] = field(default_factory=lambda: list(LAYOUTS))
    layout_weights: list[float] = field(default_factory=lambda: [1, 1, 1, 1, 1, 1, 4, 4, 2])
    #: splits whose scenes take their layouts in proportion to ``layout_weights`` (systematic
    #: sampling, ``sim.scene.stratified_layouts``) instead of drawing them: a 16-scene test
    #: split then holds every layout, where a random draw of 12 can miss some and repeat others
    stratify_layouts: list[str] = field(default_factory=list)
    warmup_s: float = 3.0           # simulated before recording starts, so IDM traffic settles
    duration_s: float = 20.0        # recorded at track_hz
    track_hz: float = 10.0
    sim_substeps: int = 1           # highway-env steps per 10 Hz record step
    keyframe_hz: float = 2.0
    track_past_s: float = 2.0       # Frame.agents cover [t - past, t + future] (contract: >= [t-1, t+3])
    track_future_s: float = 3.0
    window_x: list[float] = field(default_factory=lambda: [-30.0, 30.0])
    window_y: list[float] = field(default_factory=lambda: [-15.0, 15.0])
    simplify_tolerance: float = 0.1  # Douglas-Peucker tolerance of the stored ground truth, metres
    vehicle_spacing: list[float] = field(default_factory=lambda: [12.0, 35.0])  # gap range per lane, m
    truck_fraction: float = 0.12
    van_fraction: float = 0.15
    crossings_per_km: float = 6.0    # mid-block crossings
    junction_crossing_prob: float = 0.8
    pedestrians_per_crossing_min: float = 3.0   # arrival rate per crossing
    clutter_per_100m: float = 8.0    # roadside boxes (poles, bins, trees) per 100 m of road
    shard_compress: bool = True


@dataclass
class SensorConfig:
    """The synthetic sensors (see sim/lidar.py and sim/camera.py for the models)."""

    cameras: bool = True
    image_width: int = 160
    image_height: int = 90
    lidar: bool = True
    lidar_beams: int = 32
    lidar_azimuths: int = 720
    lidar_height: float = 1.84
    lidar_fov_up_deg: float = 10.0
    lidar_fov_down_deg: float = -30.0
    lidar_max_range: float = 70.0
    lidar_range_noise: float = 0.02     # metres, Gaussian
    lidar_dropout: float = 0.05         # probability a return is lost
    camera_noise: float = 4.0           # grey levels, Gaussian per pixel
    extrinsic_rot_noise_deg: float = 0.0   # calibration error: reported extrinsics are perturbed
    extrinsic_trans_noise_m: float = 0.0
    raster_resolution: float = 0.1     # ground raster (paint, asphalt) cell, metres
    raster_extent: float = 51.2        # half size of the ground raster around the ego, metres


def data_config(config: dict | None) -> DataConfig:
    cfg = from_dict(DataConfig, (config or {}).get("data"), "data")
    unknown = sorted(set(cfg.layouts) - set(LAYOUTS))
    if unknown:
        raise ValueError(f"[data] layouts: unknown layout {unknown[0]!r}; known: {', '.join(LAYOUTS)}")
    if len(cfg.layout_weights) != len(cfg.layouts):
        raise ValueError(f"[data] layout_weights: expected {len(cfg.layouts)} weights, got {len(cfg.layout_weights)}")
    unknown = sorted(set(cfg.stratify_layouts) - {"train", "val", "test"})
    if unknown:
        raise ValueError(f"[data] stratify_layouts: unknown split {unknown[0]!r}; expected train, val or test")
    if min(cfg.train_scenes, cfg.val_scenes, cfg.test_scenes) < 0:
        raise ValueError("[data] scene counts must be >= 0")
    if cfg.duration_s < cfg.track_past_s + cfg.track_future_s:
        raise ValueError("[data] duration_s must be at least track_past_s + track_future_s")
    return cfg


def sensor_config(config: dict | None) -> SensorConfig:
    cfg = from_dict(SensorConfig, (config or {}).get("sensors"), "sensors")
    if cfg.image_width < 8 or cfg.image_height < 8:
        raise ValueError("[sensors] image_width/height: at least 8 pixels")
    if cfg.lidar_beams < 1 or cfg.lidar_azimuths < 8:
        raise ValueError("[sensors] lidar_beams >= 1 and lidar_azimuths >= 8")
    return cfg
