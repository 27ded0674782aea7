"""The public face of every metric in the suite: ``from eval.metrics import map_ap, forecast_metrics``."""
from forecasting.metrics import forecast_errors, forecast_metrics
from vmn.consistency import temporal_consistency
from vmn.metrics import map_ap
from vmn.polyline_distance import chamfer_distance, frechet_distance

__all__ = ["chamfer_distance", "forecast_errors", "forecast_metrics", "frechet_distance", "map_ap",
           "temporal_consistency"]
