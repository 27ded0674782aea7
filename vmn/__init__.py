"""vmn: vectorized map types, polyline geometry, map AP and the VectorMapNet model."""
from vmn.types import (LABELS, MAP_CLASSES, AgentTrack, Camera, Forecast, Frame, MapElement,
                       VectorMap, Window)

__all__ = ["LABELS", "MAP_CLASSES", "AgentTrack", "Camera", "Forecast", "Frame", "MapElement",
           "VectorMap", "Window"]
