"""Hyperparameters of VectorMapNet (``[map_model]``) and of its training (``[map_train]``).

The defaults are the CPU preset of ``configs/default.toml``; ``configs/paper.toml``
holds the paper's sizes (ResNet-50, d = 256, 6 + 6 decoder layers, 100 queries,
BEV at full 200 x 100 resolution). Every module reads its numbers from here, so
nothing is hard-coded in an ``__init__``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from vmn.config import ConfigError, from_dict, to_dict

MODALITIES = ("camera", "lidar", "fusion")


@dataclass
class CameraConfig:
    """ResNet backbone + FPN-style neck + IPM onto ground planes."""

    image_size: tuple[int, int] = (96, 160)            # (H, W) every image is resized to
    block: str = "basic"                               # "basic" (ResNet-18/34) or "bottleneck" (ResNet-50)
    layers: tuple[int, ...] = (1, 1, 1, 1)             # residual blocks per stage
    widths: tuple[int, ...] = (16, 32, 64, 128)        # channels per stage (x4 for bottleneck)
    neck_channels: int = 64                            # FPN output channels
    neck_stride: int = 8                               # the single neck output level, stride vs the image
    plane_heights: tuple[float, ...] = (-1.1, 0.0, 0.5, 1.1)  # official IPM planes, metres (z up)
    out_channels: int = 64                             # C1 of the paper


@dataclass
class LidarConfig:
    """PointPillars with dynamic voxelization on the BEV grid, then a small BEV CNN."""

    z_range: tuple[float, float] = (-3.0, 3.0)         # points outside are dropped
    pointnet_channels: int = 64                        # the paper's single-layer PointNet width
    max_points: int = 40000                            # a frame with more is subsampled (deterministically)
    cnn_channels: int = 64
    out_channels: int = 64                             # C2 of the paper


@dataclass
class DetectorConfig:
    num_queries: int = 60                              # N_max (paper 100)
    keypoint: str = "bbox"                             # bbox (k=2) | sme (k=3) | extreme (k=4)
    layers: int = 3
    heads: int = 4
    ffn_dim: int = 256
    deform_points: int = 4                             # sampling points per head and level
    dropout: float = 0.1
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cls_weight: float = 2.0                            # the paper's loss / matching-cost weights
    reg_weight: float = 0.1
    iou_weight: float = 1.0
    # Inference: keep detections above this score. Map AP ranks every detection by its score, so a
    # high threshold only cuts the ranking's tail (0.3 scored 2 Chamfer mAP lower than 0.1);
    # consumers that want only confident elements filter by score themselves (the planner does).
    score_threshold: float = 0.1
    max_elements: int = 35                             # inference: at most this many per frame
    # Inference: a decoded line's score is the detection score x exp(-gap / extent_tau), where gap
    # is the mean distance (metres) between the corners of the line's bounding box and of the
    # keypoints it was drawn from: a line that strays from its box is less likely right (0: off,
    # as the paper; configs/default.toml sets 4 m).
    extent_tau: float = 0.0


@dataclass
class GeneratorConfig:
    layers: int = 3
    heads: int = 4
    ffn_dim: int = 256
    dropout: float = 0.1
    max_vertices: int = 40                             # longer GT polylines are subsampled to this
    memory: str = "box"                                # "box": BEV sampled in the keypoint box; "full": whole BEV
    box_samples: int = 8                               # box memory is box_samples x box_samples tokens
    box_margin: float = 2.0                            # metres added around the keypoint box
    noise_prob: float = 0.3                            # vertex-noise augmentation (paper: p = 0.3)
    noise_std: float = 1.0                             # in grid cells
    # Training on true keypoints (stages 1 and 3): Gaussian noise of this std (metres) on every
    # keypoint, along and across the axis of the element's larger extent, so that the generator
    # learns to draw from a box as the detector finds it (0, 0: off, as the paper).
    keypoint_noise: tuple[float, float] = (0.0, 0.0)
    sampling: str = "curvature"                        # GT vertex sampling: curvature | fixed | none
    decoding: str = "greedy"                           # greedy | top_p
    top_p: float = 0.9
    # Inference: a vertex coordinate is the p-weighted mean of the cells within this many of the
    # decoded token (0: the token's cell centre, as the paper). configs/default.toml sets 16 cells
    # (4.8 m) with detector.extent_tau = 4, both chosen on the validation split (BENCHMARKS.md).
    vertex_window: int = 0


@dataclass
class MapModelConfig:
    modality: str = "fusion"                           # camera | lidar | fusion
    classes: tuple[str, ...] = ("ped_crossing", "divider", "boundary")
    window: tuple[float, float, float, float] = (-30.0, 30.0, -15.0, 15.0)  # xmin, xmax, ymin, ymax
    grid: tuple[int, int] = (200, 100)                 # (nx, ny) token grid, 0.3 m cells
    d_model: int = 128
    bev_downsample: int = 4                            # BEV features at grid / this (paper: 1)
    bev_levels: int = 2                                # scales the deformable attention reads
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)

    def __post_init__(self):
        if self.modality not in MODALITIES:
            raise ConfigError(f"[map_model] modality: expected one of {', '.join(MODALITIES)}, got {self.modality!r}")
        if self.detector.keypoint not in ("bbox", "sme", "extreme"):
            raise ConfigError(f"[map_model.detector] keypoint: expected bbox, sme or extreme, "
                              f"got {self.detector.keypoint!r}")
        if self.generator.memory not in ("box", "full"):
            raise ConfigError(f"[map_model.generator] memory: expected box or full, got {self.generator.memory!r}")
        if self.generator.sampling not in ("curvature", "fixed", "none"):
            raise ConfigError(f"[map_model.generator] sampling: expected curvature, fixed or none, "
                              f"got {self.generator.sampling!r}")
        if self.generator.decoding not in ("greedy", "top_p"):
            raise ConfigError(f"[map_model.generator] decoding: expected greedy or top_p, "
                              f"got {self.generator.decoding!r}")
        if self.detector.extent_tau < 0:
            raise ConfigError(f"[map_model.detector] extent_tau: expected metres >= 0 (0: off), "
                              f"got {self.detector.extent_tau}")
        if not 0.0 <= self.detector.score_threshold <= 1.0:
            raise ConfigError(f"[map_model.detector] score_threshold: expected a score in [0, 1], "
                              f"got {self.detector.score_threshold}")
        if self.detector.max_elements < 1:
            raise ConfigError(f"[map_model.detector] max_elements: expected at least 1, got {self.detector.max_elements}")
        if not 0.0 < self.generator.top_p <= 1.0:
            raise ConfigError(f"[map_model.generator] top_p: expected a probability in (0, 1], got {self.generator.top_p}")
        if len(self.generator.keypoint_noise) != 2 or not all(0 <= v < float("inf")
                                                                for v in self.generator.keypoint_noise):
            raise ConfigError(f"[map_model.generator] keypoint_noise: expected [along, across] metres >= 0, "
                              f"got {list(self.generator.keypoint_noise)}")
        if self.generator.vertex_window < 0:
            raise ConfigError(f"[map_model.generator] vertex_window: expected a cell count >= 0, "
                              f"got {self.generator.vertex_window}")
        nx, ny = self.grid
        if nx % self.bev_downsample or ny % self.bev_downsample:
            raise ConfigError(f"[map_model] bev_downsample {self.bev_downsample} must divide the grid {self.grid}")


@dataclass
class MapTrainConfig:
    epochs: int = 60                                   # stage 1: teacher forcing on GT keypoints
    finetune_epochs: int = 0                           # stage 2: generator on predicted keypoints
    # Stage 3: the generator alone, teacher-forced on true keypoints, reading the BEV features that
    # `predict-map --bev-out` cached for the training frames (`train-map --bev-features`): an
    # encoder-free step takes about a quarter of a stage-1 step's time. The features must come from this
    # model's BEV extractor, so stage 3 follows a warm start (--init-from), not a stage 1.
    generator_epochs: int = 0
    # Stage 2 draws a line from its matched prediction's keypoints only where each of them is within
    # this many metres (per axis) of the truth, and from the true keypoints elsewhere; 0: always
    # from the prediction (the paper). Hungarian matching pairs every true line with some query,
    # however far off, and a generator taught to draw the truth from a box elsewhere learns to ignore its box.
    finetune_keypoint_gate: float = 0.0
    batch_size: int = 4
    lr: float = 5e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 200
    decay_epochs: tuple[float, ...] = (50,)            # lr x decay_factor at each of these epochs (0.5: mid-epoch 1)
    decay_factor: float = 0.1
    grad_clip: float = 5.0
    val_every: int = 5                                 # epochs between validations (0: never)
    checkpoint_every: int = 1                          # epochs between checkpoints
    num_workers: int = 0

    def __post_init__(self):
        if self.generator_epochs < 0:
            raise ConfigError(f"[map_train] generator_epochs: expected a count >= 0, got {self.generator_epochs}")
        if not 0.0 <= self.finetune_keypoint_gate < float("inf"):
            raise ConfigError(f"[map_train] finetune_keypoint_gate: expected metres >= 0 (0: off), "
                              f"got {self.finetune_keypoint_gate}")


# Settings that change how a trained model decodes, not what it learnt: a run's config applies
# them to a checkpoint trained with other values, and two [map_model] tables that differ only
# here describe the same trained model.
INFERENCE_FIELDS = {"detector": ("score_threshold", "max_elements", "extent_tau"),
                    "generator": ("decoding", "top_p", "vertex_window")}


def without_inference(table: dict) -> dict:
    """A resolved [map_model] table (``to_dict`` of a ``MapModelConfig``) less its inference settings."""
    return _without(table, INFERENCE_FIELDS)


def _without(table: dict, fields: dict[str, tuple[str, ...]]) -> dict:
    """``table`` less the ``fields`` of each of its sections."""
    out = dict(table)
    for section, names in fields.items():
        out[section] = {k: v for k, v in table.get(section, {}).items() if k not in names}
    return out


# Fields that shape no weight and only change how a model trains or reads its memory: a warm
# restart (``train-map --init-from``) may change them, e.g. a finer generator memory grid.
WARM_START_FIELDS = {"detector": ("dropout",),
                     "generator": ("dropout", "box_samples", "box_margin", "noise_prob", "noise_std",
                                   "keypoint_noise")}


def without_warm_start_fields(table: dict) -> dict:
    """A resolved [map_model] table less its inference settings and ``WARM_START_FIELDS``: two
    models whose tables agree here may start one from the other."""
    return _without(without_inference(table), WARM_START_FIELDS)


def inference_settings(config: MapModelConfig) -> dict:
    """{"detector": {...}, "generator": {...}}: the inference settings alone (e.g. for a stage key)."""
    return {section: {name: getattr(getattr(config, section), name) for name in names}
            for section, names in INFERENCE_FIELDS.items()}


def inference_source(config: dict) -> dict | None:
    """The inference settings a command's config names, ``{"detector": {...}, "generator": {...}}``,
    or None when it names none. The settings it leaves out keep the checkpoint's own values, so
    ``--set map_model.detector.max_elements=50`` changes the cap alone."""
    table = config.get("map_model")
    if not table:
        return None
    model_config(table)   # refuses unknown keys and wrong types
    named = {section: {name: table[section][name] for name in names if name in table.get(section, {})}
             for section, names in INFERENCE_FIELDS.items()}
    return named if any(named.values()) else None


def apply_inference(config: MapModelConfig, source: MapModelConfig | dict) -> None:
    """Set ``config``'s inference settings (a loaded model's, in place: its modules hold it) to
    every one of a ``MapModelConfig``'s, or to those a dict from ``inference_source`` names. The
    result is checked as a whole first, so a bad value leaves ``config`` as it was."""
    table = to_dict(config)
    for section, names in INFERENCE_FIELDS.items():
        if isinstance(source, MapModelConfig):
            table[section].update({name: getattr(getattr(source, section), name) for name in names})
        else:
            table[section].update(source.get(section, {}))
    checked = model_config(table)
    for section, names in INFERENCE_FIELDS.items():
        for name in names:
            setattr(getattr(config, section), name, getattr(getattr(checked, section), name))


def model_config(data: dict | None) -> MapModelConfig:
    return from_dict(MapModelConfig, data, "map_model")


def train_config(data: dict | None) -> MapTrainConfig:
    return from_dict(MapTrainConfig, data, "map_train")


__all__ = ["CameraConfig", "DetectorConfig", "GeneratorConfig", "INFERENCE_FIELDS", "LidarConfig",
           "MapModelConfig", "MapTrainConfig", "MODALITIES", "apply_inference", "inference_settings", "inference_source",
           "model_config", "to_dict", "train_config", "without_inference"]
