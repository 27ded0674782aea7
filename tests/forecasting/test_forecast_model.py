from dataclasses import replace

import numpy as np
import pytest
import torch

from forecasting.encoding import MAP_FEATURES, collate, encode_maps
from forecasting.map_sources import GroundTruthMap
from forecasting.model import ForecastModelConfig, build
from forecasting.rts import assign_regions, fit_region_centers, rts_loss, select_modes
from forecasting.samples import ForecastDataConfig, extract_samples
from forecasting.train import collate_for
from vmn.types import LABELS, MapElement, VectorMap, Window

TINY = ForecastModelConfig(d_model=32, feedforward=64, motion_layers=1, map_layers=1, social_layers=1,
                           subgraph_layers=2, num_regions=3, proposals_per_region=2, num_modes=3,
                           max_polylines=6, polyline_points=8)


@pytest.fixture(scope="module")
def samples(synthetic_frames):
    return extract_samples(synthetic_frames["train"][:12], GroundTruthMap())


def batch_of(samples, config=TINY, neighbors=4):
    return collate(samples, neighbors, config.max_polylines, config.polyline_points)


def encode_map(vector_map, max_polylines, points_per_polyline):
    features, valid = encode_maps([vector_map], max_polylines, points_per_polyline)
    return features[0], valid[0]


def test_map_encoding_features():
    vector_map = VectorMap("s/1", [
        MapElement("boundary", [[50.0, 0.0], [60.0, 0.0]]),
        MapElement("divider", [[0.0, 1.0], [10.0, 1.0]], score=0.5, point_scores=[1.0, 0.0]),
    ])
    features, valid = encode_map(vector_map, max_polylines=3, points_per_polyline=5)
    assert features.shape == (3, 5, MAP_FEATURES) and valid.tolist() == [True, True, False]
    divider = features[0]  # the nearest element comes first
    np.testing.assert_allclose(divider[:, :2], [[0, 1], [2.5, 1], [5, 1], [7.5, 1], [10, 1]])
    np.testing.assert_allclose(divider[:, 2:4], [[1, 0]] * 5)
    np.testing.assert_allclose(divider[:, 4], [1.0, 0.75, 0.5, 0.25, 0.0])   # vertex scores interpolated
    np.testing.assert_allclose(divider[:, 5], 0.5)                            # instance score
    assert divider[0, 6 + LABELS.index("divider")] == 1 and divider[0, 6:].sum() == 1
    assert features[1, 0, 6 + LABELS.index("boundary")] == 1 and features[1, :, 4].min() == 1.0
    assert not features[2].any()
    features, valid = encode_map(vector_map, max_polylines=1, points_per_polyline=5)
    assert valid.tolist() == [True] and features[0, 0, 0] == 0.0             # only the nearest kept


def test_window_sides_are_classless_elements_on_the_window(samples):
    # An empty map in a 60 x 30 m window, the agent at the ego: only the four sides, nearest
    # first (the sides 15 m away, then those 30 m away; ties in the order bottom, right, top, left).
    empty = replace(samples[0], ego_map=VectorMap("s/1", [], window=Window(-30.0, 30.0, -15.0, 15.0)),
                    agent_from_ego=np.eye(3))
    batch = collate([empty], 0, 6, 3, window_sides=True)
    features, valid = batch["map"][0].numpy(), batch["map_valid"][0].numpy()
    assert valid.tolist() == [True] * 4 + [False] * 2
    np.testing.assert_allclose(features[0, :, :2], [[-30, -15], [0, -15], [30, -15]])   # bottom
    np.testing.assert_allclose(features[0, :, 2:4], [[1, 0]] * 3)
    np.testing.assert_allclose(features[1, :, :2], [[30, 15], [0, 15], [-30, 15]])      # top
    np.testing.assert_allclose(features[2, :, :2], [[30, -15], [30, 0], [30, 15]])      # right
    np.testing.assert_allclose(features[3, :, :2], [[-30, 15], [-30, 0], [-30, -15]])   # left
    assert not features[:4, :, 4:].any()   # scores 0 and no class


def test_window_sides_move_with_the_agent_and_leave_the_elements_as_they_were(samples):
    sample = samples[0]
    plain = collate([sample], 0, 40, 8)
    sided = collate([sample], 0, 40, 8, window_sides=True)
    plain_valid, sided_valid = plain["map_valid"][0].numpy(), sided["map_valid"][0].numpy()
    assert sided_valid.sum() == plain_valid.sum() + 4
    classless = sided_valid & (sided["map"][0, :, 0, 6:].sum(dim=-1) == 0).numpy()
    assert classless.sum() == 4
    # The map's own elements are encoded as before (the same rows, in the same nearest-first order).
    torch.testing.assert_close(sided["map"][0][sided_valid & ~classless], plain["map"][0][plain_valid])
    # Each side's vertices, back in the ego frame, lie on the window's boundary.
    ego_from_agent = np.linalg.inv(sample.agent_from_ego)
    xy = sided["map"][0][classless][..., :2].numpy().reshape(-1, 2).astype(np.float64)
    ego = xy @ ego_from_agent[:2, :2].T + ego_from_agent[:2, 2]
    window = sample.ego_map.window
    to_side = np.min(np.abs(ego[:, [0, 0, 1, 1]] - [window.xmin, window.xmax, window.ymin, window.ymax]), axis=1)
    np.testing.assert_allclose(to_side, 0.0, atol=1e-3)
    assert window.contains(ego * 0.999).all()


def test_a_forecaster_with_window_sides_reads_them(samples):
    data = ForecastDataConfig()
    history, future = samples[0].history.shape[0], samples[0].future.shape[0]
    sided = build(replace(TINY, window_sides=True), history, future, use_map=True)
    plain = build(TINY, history, future, use_map=True)
    counts = [collate_for(model, samples[:4], data)["map_valid"].sum(dim=1) for model in (sided, plain)]
    assert (counts[0] > counts[1]).all()
    with torch.no_grad():
        trajectories, _ = sided(collate_for(sided, samples[:4], data))
    assert torch.isfinite(trajectories).all()


def test_forward_classes_run_the_way_the_agent_drives():
    vector_map = VectorMap("s/1", [
        MapElement("centerline", [[10.0, 2.0], [0.0, 2.0]], point_scores=[1.0, 0.0]),   # drawn backwards
        MapElement("centerline", [[0.0, -2.0], [10.0, -2.0]]),                           # drawn forwards
        MapElement("divider", [[10.0, 5.0], [0.0, 5.0]]),                                # not a forward class
    ])
    drawn, _ = encode_maps([vector_map], 3, 3)
    turned, _ = encode_maps([vector_map], 3, 3, forward_classes=("centerline",))
    backwards, forwards, divider = turned[0]
    np.testing.assert_allclose(backwards[:, :2], [[0, 2], [5, 2], [10, 2]])
    np.testing.assert_allclose(backwards[:, 2:4], [[1, 0]] * 3)
    np.testing.assert_allclose(backwards[:, 4], [0.0, 0.5, 1.0])      # the vertex scores turn with it
    np.testing.assert_array_equal(forwards, drawn[0, 1])
    np.testing.assert_array_equal(divider, drawn[0, 2])
    assert not np.array_equal(backwards, drawn[0, 0])


def test_derived_forward_refuses_a_class_set_with_centerlines():
    assert ForecastModelConfig(map_classes="paper", lane_centres="derived_forward").forward_classes == ("centerline",)
    assert ForecastModelConfig(map_classes="paper", lane_centres="derived").forward_classes == ()
    with pytest.raises(ValueError, match="derived_forward"):
        ForecastModelConfig(map_classes="lanes", lane_centres="derived_forward")


def test_nearest_elements_by_distance_to_their_segments():
    # A long two-point lane passing 1 m beside the agent is nearer than a short one 5 m ahead,
    # although both of the lane's vertices are 40 m away.
    vector_map = VectorMap("s/1", [
        MapElement("divider", [[5.0, 0.0], [6.0, 0.0]]),
        MapElement("centerline", [[-40.0, 1.0], [40.0, 1.0]]),
    ])
    features, valid = encode_map(vector_map, max_polylines=1, points_per_polyline=5)
    assert valid.tolist() == [True] and features[0, 0, 6 + LABELS.index("centerline")] == 1


def test_maps_encoded_in_chunks_as_one_call_per_chunk(samples, monkeypatch):
    """A batch larger than MAP_CHUNK is encoded chunk by chunk: each chunk exactly as its own
    call, and all of it within rounding of one call over every map."""
    import forecasting.encoding as encoding

    monkeypatch.setattr(encoding, "MAP_CHUNK", 5)
    chunked = batch_of(samples)
    maps = [s.map for s in samples]
    assert len(maps) > 10   # three chunks or more
    for first in range(0, len(maps), 5):
        features, valid = encode_maps(maps[first:first + 5], TINY.max_polylines, TINY.polyline_points)
        np.testing.assert_array_equal(chunked["map"][first:first + 5].numpy(), features)
        np.testing.assert_array_equal(chunked["map_valid"][first:first + 5].numpy(), valid)
    whole, whole_valid = encode_maps(maps, TINY.max_polylines, TINY.polyline_points)
    np.testing.assert_array_equal(chunked["map_valid"].numpy(), whole_valid)
    np.testing.assert_allclose(chunked["map"].numpy(), whole, atol=1e-5)


def test_collation_moves_each_shared_ego_map_as_its_agent_frame_map(samples):
    """collate encodes the samples' ego maps moved into their agent frames to the bit as
    ``encode_maps`` of each sample's own agent-frame map, an empty map and the points of
    elements with vertex scores included; a non-finite transform is refused."""
    import dataclasses

    assert len({id(s.ego_map) for s in samples}) < len(samples)   # frames share their ego map
    empty = dataclasses.replace(samples[0], ego_map=VectorMap(samples[0].frame_id, []))
    scored = VectorMap("s/1", [MapElement("divider", [[0.0, 1.0], [10.0, 1.0], [12.0, 3.0]], score=0.5,
                                          point_scores=[1.0, 0.2, 0.0])])
    mixed = [*samples[:4], empty, dataclasses.replace(samples[1], ego_map=scored), *samples[4:]]
    batch = batch_of(mixed)
    features, valid = encode_maps([s.map for s in mixed], TINY.max_polylines, TINY.polyline_points)
    np.testing.assert_array_equal(batch["map"].numpy(), features)
    np.testing.assert_array_equal(batch["map_valid"].numpy(), valid)
    assert not valid[4].any() and valid[5, 0] and features[5, 0, -1, 4] == 0.0
    broken = dataclasses.replace(samples[2], agent_from_ego=np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        batch_of([samples[0], broken])


def test_shapes_and_cumulative_offsets(samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=True)
    batch = batch_of(samples[:5])
    trajectories, logits = model(batch)
    assert trajectories.shape == (5, 6, 30, 2) and logits.shape == (5, 6)
    # The regression head predicts per-step offsets; the trajectory is their running sum.
    offsets = model.regression(torch.zeros(1, TINY.d_model)).view(30, 2)
    np.testing.assert_allclose(torch.cumsum(offsets, 0).detach() * TINY.coord_scale,
                               (offsets.cumsum(0) * TINY.coord_scale).detach())
    modes, probs = select_modes(trajectories, logits, 3)
    assert modes.shape == (5, 3, 30, 2)
    torch.testing.assert_close(probs.sum(1), torch.ones(5))


def test_none_model_ignores_the_map(samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=False).eval()
    assert not any("map" in name or "subgraph.layers" in name for name, _ in model.named_parameters()
                   if not name.startswith("agent_subgraph"))
    batch = batch_of(samples[:6])
    with torch.no_grad():
        reference = model({k: v for k, v in batch.items() if not k.startswith("map")})
        garbage = dict(batch, map=torch.randn_like(batch["map"]) * 100, map_valid=torch.ones_like(batch["map_valid"]))
        for candidate in (batch, garbage):
            out = model(candidate)
            torch.testing.assert_close(out[0], reference[0], rtol=0, atol=0)
            torch.testing.assert_close(out[1], reference[1], rtol=0, atol=0)


def test_map_model_reads_the_map(samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=True).eval()
    batch = batch_of(samples[:6])
    with torch.no_grad():
        base = model(batch)[0]
        moved = dict(batch, map=batch["map"] + torch.tensor([5.0, 0.0] + [0.0] * (MAP_FEATURES - 2)))
        assert (model(moved)[0] - base).abs().max() > 1e-4
        # An empty map is allowed: the learned empty-map token keeps attention defined.
        empty = dict(batch, map_valid=torch.zeros_like(batch["map_valid"]))
        assert torch.isfinite(model(empty)[0]).all()


def test_padding_changes_nothing(samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=True).eval()
    with torch.no_grad():
        a = model(batch_of(samples[:4], neighbors=2))
        b = model(batch_of(samples[:4], neighbors=6))
    # Samples with <= 2 neighbours see the same inputs, padded further.
    few = [i for i, s in enumerate(samples[:4]) if len(s.neighbors) <= 2]
    for i in few:
        torch.testing.assert_close(a[0][i], b[0][i], rtol=1e-5, atol=1e-5)
    # Likewise unused map slots: these maps have <= 6 elements.
    assert all(len(s.map.elements) <= 6 for s in samples[:4])
    wide = collate(samples[:4], 4, 12, TINY.polyline_points)
    with torch.no_grad():
        torch.testing.assert_close(model(wide)[0], model(batch_of(samples[:4]))[0], rtol=1e-5, atol=1e-5)


def test_regions_assigned_by_ground_truth_endpoint():
    centers = torch.tensor([[30.0, 0.0], [20.0, 15.0], [20.0, -15.0]])
    endpoints = torch.tensor([[28.0, 1.0], [19.0, 12.0], [25.0, -9.0], [5.0, 3.0]])
    # The last one: 19.2 m from [20, 15], 23.4 m from [20, -15], 25.2 m from [30, 0].
    assert assign_regions(endpoints, centers).tolist() == [0, 1, 2, 1]


def test_rts_trains_only_the_region_proposals():
    torch.manual_seed(0)
    future = torch.zeros(1, 4, 2)
    future[0, :, 0] = torch.arange(1, 5.0)
    trajectories = torch.randn(1, 6, 4, 2, requires_grad=True)   # 3 regions x 2 proposals
    logits = torch.zeros(1, 6, requires_grad=True)
    with torch.no_grad():
        trajectories[0, 0] = future[0]           # perfect, but in region 0
        trajectories[0, 5] = future[0] + 0.1     # the best of region 2
    loss, _ = rts_loss(trajectories, logits, future, torch.tensor([2]), proposals_per_region=2,
                       confidence_weight=1.0)
    loss.backward()
    moved = trajectories.grad.abs().sum(dim=(2, 3))[0]
    assert moved[5] > 0 and torch.all(moved[:5] == 0)   # only the best proposal of the GT region regresses
    assert logits.grad[0, 5] < 0 and torch.all(logits.grad[0, :5] > 0)  # its confidence is the target


def test_region_centres_fit_is_seeded_and_ordered():
    rng = np.random.default_rng(0)
    endpoints = np.concatenate([rng.normal([30, 0], 1, (50, 2)), rng.normal([20, 10], 1, (50, 2)),
                                rng.normal([20, -10], 1, (50, 2))])
    a, b = fit_region_centers(endpoints, 3, seed=1), fit_region_centers(endpoints, 3, seed=1)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, [[20, -10], [30, 0], [20, 10]], atol=0.5)   # sorted by angle
    with pytest.raises(ValueError, match="at least 3"):
        fit_region_centers(endpoints[:2], 3)


@pytest.mark.slow
def test_overfits_a_small_batch(samples):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = build(TINY, 11, 30, use_map=True)
    batch = batch_of(samples[:8])
    centers = fit_region_centers(batch["future"][:, -1].numpy(), TINY.num_regions, 0)
    model.region_centers.copy_(torch.from_numpy(centers).float())
    regions = assign_regions(batch["future"][:, -1], model.region_centers)
    # A constant rate leaves the last step wherever the loss happens to oscillate; decaying it
    # to zero ends on a settled model (over seeds 0-2, top-1 ADE 0.18-0.24 m).
    steps = 500
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1 - step / steps)
    for _ in range(steps):
        trajectories, logits = model(batch)
        loss, _ = rts_loss(trajectories, logits, batch["future"], regions, TINY.proposals_per_region, 1.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    with torch.no_grad():
        trajectories, logits = model.eval()(batch)
        best = trajectories[torch.arange(8), logits.argmax(1)]
        ade = (best - batch["future"]).norm(dim=-1).mean()
    assert ade < 0.3, f"top-1 ADE after overfitting {ade:.3f} m"


def test_no_neighbour_slots_at_all(samples):
    torch.manual_seed(0)
    model = build(TINY, 11, 30, use_map=False).eval()
    batch = collate(samples[:3], 0, TINY.max_polylines, TINY.polyline_points)
    assert batch["neighbors"].shape == (3, 0, 11, 4)
    with torch.no_grad():
        trajectories, logits = model(batch)
    assert torch.isfinite(trajectories).all() and torch.isfinite(logits).all()


def test_velocity_anchor_rolls_the_history_forward():
    from forecasting.model import constant_velocity_rollout

    history = torch.zeros(2, 4, 4)
    history[0, :, 0] = torch.tensor([-3.0, -2.0, -1.0, 0.0])      # 1 m per step along x
    history[1, :, 1] = torch.tensor([-9.0, 0.0, 0.0, 0.0])        # only steps 0 and 3 observed
    valid = torch.tensor([[True, True, True, True], [True, False, False, True]])
    rollout = constant_velocity_rollout(history, valid, 3)
    torch.testing.assert_close(rollout[0], torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))
    torch.testing.assert_close(rollout[1], torch.tensor([[0.0, 3.0], [0.0, 6.0], [0.0, 9.0]]))
    still = constant_velocity_rollout(history, torch.tensor([[False, False, False, True]] * 2), 3)
    assert still.abs().sum() == 0
    # With the anchor on, a model whose regression head outputs zeros predicts constant velocity.
    config = ForecastModelConfig(**{**TINY.__dict__, "velocity_anchor": True})
    model = build(config, 4, 3, use_map=False).eval()
    torch.nn.init.zeros_(model.regression[-1].weight)
    torch.nn.init.zeros_(model.regression[-1].bias)
    batch = {"history": history, "history_valid": valid, "neighbors": torch.zeros(2, 0, 4, 4),
             "neighbors_valid": torch.zeros(2, 0, 4, dtype=torch.bool)}
    with torch.no_grad():
        trajectories, _ = model(batch)
    torch.testing.assert_close(trajectories, rollout[:, None].expand(-1, 6, -1, -1))
