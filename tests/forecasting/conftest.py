import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def synthetic_frames():
    from forecasting.synthetic import make_frames
    return {"train": make_frames(4, 1, "train"), "val": make_frames(1, 2, "val"), "test": make_frames(1, 3, "test")}
