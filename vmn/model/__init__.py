"""VectorMapNet in plain PyTorch: BEV features, element detector, polyline generator.

``load_model(path)`` returns a trained model; ``model.predict(frame) -> VectorMap``.
"""
from vmn.model.checkpoint import CheckpointError, load_model
from vmn.model.config import MapModelConfig, MapTrainConfig, model_config, train_config
from vmn.model.predict import predict_frames
from vmn.model.vectormapnet import VectorMapNet, build_model

__all__ = ["CheckpointError", "MapModelConfig", "MapTrainConfig", "VectorMapNet", "build_model", "load_model",
           "model_config", "predict_frames", "train_config"]
