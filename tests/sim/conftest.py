import pytest

from sim.config import data_config, sensor_config
from sim.dataset import generate_dataset, quick_config
from sim.scene import generate_scene


@pytest.fixture(scope="session")
def quick():
    return quick_config()


@pytest.fixture(scope="session")
def quick_dataset(tmp_path_factory, quick):
    out = tmp_path_factory.mktemp("quick")
    manifest = generate_dataset(quick, out, seed=0, workers=1)
    return out, manifest


@pytest.fixture(scope="session")
def make_scene():
    return scene_arrays


def scene_arrays(layout: str, index: int = 0, data: dict | None = None, sensors: dict | None = None):
    """One generated scene of ``layout`` with small but test-worthy sensors."""
    config = {"data": {"layouts": [layout], "layout_weights": [1.0], "warmup_s": 1.0, "duration_s": 8.0,
                       "track_past_s": 1.0, "track_future_s": 3.0, **(data or {})},
              "sensors": {"image_width": 64, "image_height": 36, "lidar_azimuths": 512, **(sensors or {})}}
    return generate_scene(index, 0, data_config(config), sensor_config(config))
