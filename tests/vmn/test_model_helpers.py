"""Tiny VectorMapNet configs for the model and training tests (no tests here): the ``quick`` preset plus overrides."""
import dataclasses
import tomllib
from pathlib import Path

from vmn.model.config import MapTrainConfig, model_config, train_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def preset(name: str) -> dict:
    return tomllib.loads((CONFIGS / f"{name}.toml").read_text(encoding="utf-8"))


def tiny_model_config(modality: str = "lidar", keypoint: str = "bbox", memory: str = "box",
                      bev_levels: int = 1, max_vertices: int = 12):
    config = model_config(preset("quick")["map_model"])
    config.detector = dataclasses.replace(config.detector, keypoint=keypoint)
    config.generator = dataclasses.replace(config.generator, memory=memory, max_vertices=max_vertices)
    return dataclasses.replace(config, modality=modality, bev_levels=bev_levels)


def tiny_train_config(epochs: int = 2, **overrides) -> MapTrainConfig:
    values = dataclasses.asdict(train_config(preset("quick")["map_train"]))
    values.update({"epochs": epochs, "val_every": 0, **overrides})
    return train_config(values)
