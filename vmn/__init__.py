"""vmn: vectorized map types, polyline geometry, map AP and the VectorMapNet model."""
from vmn.types import (LABELS, MAP_CLASSES, AgentTrack, Camera, Forecast, Frame, MapElement,
                       VectorMap, Window)

__all__ = ["LABELS", "MAP_CLASSES", "AgentTrack", "Camera", "Forecast", "Frame", "MapElement",
           "VectorMap", "Window"]


def __getattr__(name):
    # ``vmn.load_model(path)`` without importing torch on ``import vmn``.
    if name == "load_model":
        from vmn.model.checkpoint import load_model

        return load_model
    raise AttributeError(f"module 'vmn' has no attribute {name!r}")
