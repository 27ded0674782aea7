"""Device placement: the models create every tensor on their input's device.

CI has no GPU, so the check runs on the CPU with torch's *default* device set to ``meta``:
a tensor made without ``device=`` then lands on ``meta``, and arithmetic, ``cat`` or
``index_add`` that mixes it with the model's CPU tensors fails. Plain indexing with a ``meta``
index does not fail, so the check is strong, not complete; the training loops around the models
are checked by reading, and on the CPU by the rest of the suite.
"""
import dataclasses
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_model_helpers import tiny_model_config  # noqa: E402
from vmn.device import resolve_device  # noqa: E402
from vmn.model.synthetic import toy_frames  # noqa: E402
from vmn.model.vectormapnet import VectorMapNet  # noqa: E402
from vmn.types import VectorMap  # noqa: E402


@pytest.fixture
def default_device_meta():
    torch.set_default_device("meta")
    yield
    # None, not "cpu": a default device leaves a torch-function mode on the stack, which turns off
    # nn.MultiheadAttention's fused path in this thread alone (the forecaster's fast-path tests
    # then compare two kernels).
    torch.set_default_device(None)


@pytest.mark.slow
@pytest.mark.parametrize("modality, memory", [("fusion", "box"), ("camera", "full")])
def test_the_map_model_makes_no_tensor_off_its_device(modality, memory, default_device_meta):
    torch.set_default_device("cpu")
    torch.manual_seed(0)
    model = VectorMapNet(tiny_model_config(modality, memory=memory))
    model.config.detector.score_threshold = 0.0   # decode every query, so the decoder runs
    frames = toy_frames(3, seed=0, n_ground=2000)
    empty = dataclasses.replace(frames[2], gt_map=VectorMap(frames[2].frame_id, [], frames[2].gt_map.window))
    batch = model.encoder([frames[0], frames[1], empty])   # the matcher's frame with nothing to match too
    torch.set_default_device("meta")
    for stage in (1, 2):
        model.train()
        loss, _ = model(batch, stage)
        loss.backward()
        assert loss.device.type == "cpu"
    model.eval()
    maps = model.predict_batch(batch)
    assert sum(len(m.elements) for m in maps) > 0
    model.config.generator.decoding, model.config.generator.vertex_window = "top_p", 4
    sampled = model.predict_batch(batch, rng=torch.Generator(device=model.device).manual_seed(0), use_cache=False)
    assert len(sampled) == 3


def test_a_batch_moves_whole_and_stays_put_on_its_own_device():
    model = VectorMapNet(tiny_model_config("fusion"))
    batch = model.encoder(toy_frames(1, seed=0, n_ground=500))
    moved = batch.to(torch.device("cpu"))
    assert moved.images is batch.images and moved.targets[0].tokens is batch.targets[0].tokens
    assert model.device == torch.device("cpu")


def test_device_names_are_checked():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="expected cpu, cuda, cuda:N or auto"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="torch sees no CUDA GPU"):
            resolve_device("cuda")


@pytest.mark.parametrize("use_map, velocity_anchor", [(True, True), (False, False)])
def test_the_forecaster_makes_no_tensor_off_its_device(use_map, velocity_anchor, default_device_meta):
    from forecasting.encoding import mirrored
    from forecasting.map_sources import GroundTruthMap
    from forecasting.model import ForecastModelConfig, build
    from forecasting.rts import assign_regions, rts_loss, select_modes
    from forecasting.samples import ForecastDataConfig, extract_samples
    from forecasting.synthetic import make_frames
    from forecasting.train import collate_for

    torch.set_default_device("cpu")
    data = ForecastDataConfig(max_neighbors=4)
    config = ForecastModelConfig(d_model=32, feedforward=64, motion_layers=1, map_layers=1, social_layers=1,
                                 subgraph_layers=2, num_regions=3, proposals_per_region=2, num_modes=3,
                                 max_polylines=6, polyline_points=8, velocity_anchor=velocity_anchor)
    model = build(config, data.history_steps, data.future_steps, use_map)
    batch = collate_for(model, extract_samples(make_frames(1, 1, "train")[:3], GroundTruthMap(), data), data)
    torch.set_default_device("meta")
    batch = mirrored(batch, torch.arange(len(batch["history"]), device="cpu") % 2 == 0)
    trajectories, logits = model(batch)
    regions = assign_regions(batch["future"][:, -1], model.region_centers)
    loss, _ = rts_loss(trajectories, logits, batch["future"], regions, config.proposals_per_region, 1.0)
    loss.backward()
    chosen, probabilities = select_modes(trajectories, logits, config.num_modes)
    assert chosen.device.type == probabilities.device.type == "cpu"
