"""forecasting: agent-window samples, map sources, the mmTransformer-style forecaster, baselines.

Public API for the closed loop: ``forecasting.load_model(path).predict(histories, vector_map, ego_pose)``.
The model code (and torch) loads on first use, so ``forecasting.metrics`` stays light.
"""

__all__ = ["ForecastModel", "load_model"]


def __getattr__(name):
    if name in __all__:
        from forecasting import inference
        return getattr(inference, name)
    raise AttributeError(f"module 'forecasting' has no attribute {name!r}")
