"""The forecaster's fast paths against plain reference implementations.

Map encoding is vectorised over a whole batch of maps, the polyline subgraph never
builds VectorNet's concatenation, only valid polylines are encoded, and the first
motion-decoder self-attention runs once per batch. Each must equal the obvious
way of computing the same thing. At inference (``Forecaster.modes``, ``predict_batch``)
the decoders run lean, the regression head only on the chosen proposals and the parts
of a batch on threads of their own: those must give the same numbers to the bit.
"""
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from forecasting.encoding import MAP_FEATURES, collate, distances_to_origin, encode_maps
from forecasting.map_sources import GroundTruthMap
from forecasting.model import ForecastModelConfig, _additive_mask, _lean_cross_attention, build
from forecasting.rts import select_modes
from forecasting.samples import extract_samples
from forecasting.subgraph import PolylineSubgraph
from forecasting.train import _runs_alone, predict_batch
from vmn.types import LABELS, MapElement, VectorMap


def reference_encode(vector_map: VectorMap, max_polylines: int, n: int):
    """One element at a time, as the module docstring of encoding.py describes it."""
    def distance(points):
        if len(points) == 1:
            return float(np.hypot(*points[0]))
        best = np.inf
        for a, b in zip(points[:-1], points[1:]):
            step = b - a
            t = np.clip(-(a @ step) / max(step @ step, 1e-12), 0.0, 1.0)
            best = min(best, float(np.hypot(*(a + t * step))))
        return best

    features = np.zeros((max_polylines, n, MAP_FEATURES), dtype=np.float32)
    valid = np.zeros(max_polylines, dtype=bool)
    elements = vector_map.elements
    order = sorted(range(len(elements)), key=lambda i: (distance(elements[i].points), i))[:max_polylines]
    for slot, index in enumerate(order):
        element = elements[index]
        scores = element.point_scores if element.point_scores is not None else np.ones(len(element.points))
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(element.points, axis=0), axis=1))])
        if arc[-1] <= 0:
            xy, vertex_scores = np.repeat(element.points[:1], n, axis=0), np.full(n, scores[0])
        else:
            targets = np.linspace(0.0, arc[-1], n)
            xy = np.stack([np.interp(targets, arc, element.points[:, k]) for k in (0, 1)], axis=1)
            vertex_scores = np.interp(targets, arc, scores)
        step = np.vstack([np.diff(xy, axis=0), xy[-1] - xy[-2]])
        features[slot, :, 0:2] = xy
        features[slot, :, 2:4] = step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-9)
        features[slot, :, 4] = vertex_scores
        features[slot, :, 5] = element.score
        features[slot, :, 6 + LABELS.index(element.label)] = 1.0
        valid[slot] = True
    return features, valid


# Coordinates on a 0.25 m grid keep distances between elements apart or exactly equal, so
# that the order of the nearest elements is well defined for both implementations.
coordinate = st.integers(-120, 120).map(lambda v: v / 4)
element = st.builds(
    lambda label, points, score, with_scores, seed: MapElement(
        label, points, score,
        np.random.default_rng(seed).uniform(0, 1, len(points)) if with_scores else None),
    st.sampled_from(LABELS), st.lists(st.tuples(coordinate, coordinate), min_size=2, max_size=6),
    st.floats(0, 1), st.booleans(), st.integers(0, 1000))
maps = st.lists(st.lists(element, max_size=7).map(lambda e: VectorMap("s/1", e)), min_size=1, max_size=5)


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(maps, st.integers(1, 5), st.integers(2, 6))
def test_batched_map_encoding_equals_one_element_at_a_time(batch, max_polylines, n):
    features, valid = encode_maps(batch, max_polylines, n)
    assert features.shape == (len(batch), max_polylines, n, MAP_FEATURES)
    for i, vector_map in enumerate(batch):
        expected_features, expected_valid = reference_encode(vector_map, max_polylines, n)
        np.testing.assert_array_equal(valid[i], expected_valid)
        np.testing.assert_allclose(features[i], expected_features, atol=1e-5)


def test_distance_to_a_polyline_is_to_its_segments():
    points = np.array([[3.0, 4.0], [3.0, 4.0], [6.0, 8.0], [-40.0, 1.0], [40.0, 1.0]])
    element_of_point = np.array([0, 1, 1, 2, 2])
    # One point; the nearest end of a segment; a long segment passing 1 m from the origin.
    np.testing.assert_allclose(distances_to_origin(points, element_of_point, np.array([0, 1, 3])), [5, 5, 1])


def concatenating_subgraph(subgraph: PolylineSubgraph, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """VectorNet's subgraph written out: per layer MLP, masked max-pool, concatenate; pool again."""
    def masked_max(values):
        pooled = values.masked_fill(~mask[..., None], float("-inf")).max(dim=2).values
        return torch.where(mask.any(dim=2, keepdim=True), pooled, torch.zeros_like(pooled))

    for layer in subgraph.layers:
        encoded = layer.mlp(x)
        x = torch.cat([encoded, masked_max(encoded)[:, :, None].expand_as(encoded)], dim=-1)
    return subgraph.out(masked_max(x))


def test_subgraph_equals_the_concatenating_one():
    torch.manual_seed(0)
    subgraph = PolylineSubgraph(5, 32, 3)
    x = torch.randn(4, 6, 9, 5)
    mask = torch.rand(4, 6, 9) > 0.4
    mask[0, 0] = False                       # a polyline without a valid vertex pools to zeros
    torch.testing.assert_close(subgraph(x, mask), concatenating_subgraph(subgraph, x, mask), atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def samples_with_map(synthetic_frames):
    return extract_samples(synthetic_frames["train"][:6], GroundTruthMap())


def test_first_motion_layer_equals_torchs_decoder(samples_with_map):
    torch.manual_seed(0)
    config = ForecastModelConfig(d_model=32, feedforward=64, num_regions=3, proposals_per_region=2, num_modes=3,
                                 max_polylines=6, polyline_points=8)
    model = build(config, 11, 30, use_map=True).eval()
    batch = collate(samples_with_map[:10], 4, config.max_polylines, config.polyline_points)
    with torch.no_grad():
        scaled = model._scaled(batch["history"])
        memory = model.history_encoder(scaled, batch["history_valid"])
        queries = model.proposals.weight[None].expand(len(scaled), -1, -1)
        plain = model.motion_decoder(queries, memory, memory_key_padding_mask=~batch["history_valid"])
        fast = model._first_motion_layer(len(scaled), memory, ~batch["history_valid"])
        for layer in model.motion_decoder.layers[1:]:
            fast = layer(fast, memory, memory_key_padding_mask=~batch["history_valid"])
    torch.testing.assert_close(fast, plain, atol=1e-5, rtol=1e-5)


# --- inference: Forecaster.modes and predict_batch against forward + select_modes -------------

@pytest.fixture(scope="module")
def many_samples(synthetic_frames):
    return extract_samples(synthetic_frames["train"], GroundTruthMap())


@pytest.fixture
def threads():
    """Sets torch's thread count for one test and puts it back after."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def inference_model(use_map=True, **options):
    torch.manual_seed(0)
    model = build(ForecastModelConfig(**options), 11, 30, use_map=use_map).eval()
    with torch.no_grad():   # untrained region centres and biases are zeros: give every weight a value
        for parameter in model.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.05)
    return model


def inference_batch(model, samples):
    batch = collate(samples, 8, model.config.max_polylines, model.config.polyline_points, with_future=False)
    if not model.use_map:
        batch.pop("map"), batch.pop("map_valid")
    return batch


@pytest.mark.parametrize("n_threads", [1, 2])
@pytest.mark.parametrize("use_map, options", [
    (True, {}), (False, {}), (True, {"velocity_anchor": True}),
    (True, {"num_heads": 4, "map_layers": 1, "motion_layers": 3}),
    (True, {"num_regions": 3, "proposals_per_region": 2, "num_modes": 3}),   # 6 proposals: fewer rows
])
@pytest.mark.slow
def test_modes_are_forward_then_select_modes_to_the_bit(many_samples, threads, n_threads, use_map, options):
    # modes() runs lean decoders, the first layer's query projection once and the regression head
    # on the chosen proposals only: the same numbers, bit for bit, at every batch size (one sample
    # and a handful take the fallback below _MIN_SUBSET_ROWS rows).
    threads(n_threads)
    model = inference_model(use_map, **options)
    k = model.config.num_modes
    batch = inference_batch(model, many_samples[:60])
    with torch.inference_mode():
        for n in (1, 2, 3, 13, 60):
            part = {key: value[:n] for key, value in batch.items()}
            expected_trajectories, expected_probabilities = select_modes(*model(part), k)
            trajectories, probabilities = model.modes(part, k)
            _assert_same(trajectories.numpy(), expected_trajectories.numpy(), n_threads)
            _assert_same(probabilities.numpy(), expected_probabilities.numpy(), n_threads)


def _assert_same(actual: np.ndarray, expected: np.ndarray, n_threads: int) -> None:
    """Bit for bit on one thread. On two, MKL's multithreaded kernels decide the last bits, and
    which row counts they split is a property of the CPU and the MKL build (bit-identical on the
    machines the fast paths were measured on): there the numbers must agree to 1e-5."""
    if n_threads == 1:
        assert np.array_equal(actual, expected)
    else:
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-5)


def reference_predict(model, batch, batch_size):
    """predict_batch as it was: one part after the other, forward then select_modes."""
    trajectories, probabilities = [], []
    with torch.inference_mode():
        for start in range(0, batch["history"].shape[0], batch_size):
            part = {key: value[start:start + batch_size] for key, value in batch.items()}
            t, p = select_modes(*model(part), model.config.num_modes)
            trajectories.append(t.numpy())
            probabilities.append(p.numpy())
    return np.concatenate(trajectories).astype(np.float64), np.concatenate(probabilities).astype(np.float64)


@pytest.mark.parametrize("n_threads", [1, 2])
def test_parts_on_threads_of_their_own_give_the_same_numbers(many_samples, threads, n_threads):
    # 286 samples in parts of 40: seven run on one thread each (two at a time with two threads),
    # the last, of 6 samples, runs alone on the calling thread with its thread count.
    threads(n_threads)
    model = inference_model()
    batch = inference_batch(model, many_samples)
    trajectories, probabilities = predict_batch(model, batch, 40)
    expected_trajectories, expected_probabilities = reference_predict(model, batch, 40)
    _assert_same(trajectories, expected_trajectories, n_threads)
    _assert_same(probabilities, expected_probabilities, n_threads)
    assert torch.get_num_threads() == n_threads


def test_which_parts_may_run_on_a_thread_of_their_own(many_samples):
    model = inference_model()
    batch = inference_batch(model, many_samples[:20])
    assert _runs_alone(model, batch)
    assert not _runs_alone(model, {key: value[:11] for key, value in batch.items()})   # 11 rows per product
    one_polyline = dict(batch, map_valid=torch.zeros_like(batch["map_valid"]))
    one_polyline["map_valid"][0, 0] = True                                           # 10 vertex rows
    assert not _runs_alone(model, one_polyline)
    assert _runs_alone(model, dict(batch, map_valid=torch.zeros_like(batch["map_valid"])))
    no_map = inference_model(use_map=False)
    assert _runs_alone(no_map, inference_batch(no_map, many_samples[:20]))


def test_lean_cross_attention_is_the_modules(samples_with_map):
    torch.manual_seed(0)
    attention = torch.nn.MultiheadAttention(64, 2, batch_first=True).eval()
    x, memory = torch.randn(7, 36, 64), torch.randn(7, 9, 64)
    padding = torch.rand(7, 9) > 0.5
    padding[:, 0] = False
    with torch.inference_mode():
        expected = attention(x, memory, memory, key_padding_mask=padding, need_weights=False)[0]
        lean = _lean_cross_attention(attention, x, memory, _additive_mask(padding, 2))
    assert torch.equal(lean, expected)


def test_subgraph_pools_the_same_maxima_without_autograd():
    # Without autograd the vertex max is amax (no indices); with it, max (the gradient goes to
    # one vertex of a tie). Ties are everywhere after the ReLU (zeros): the maxima must agree.
    torch.manual_seed(0)
    subgraph = PolylineSubgraph(5, 32, 3)
    x = torch.randn(3, 7, 9, 5)
    mask = torch.rand(3, 7, 9) > 0.4
    mask[0, :2] = False                      # polylines without a valid vertex pool to zeros
    for vertex_mask in (mask, None):
        with_autograd = subgraph(x, vertex_mask)
        assert with_autograd.requires_grad
        with torch.inference_mode():
            without = subgraph(x, vertex_mask)
        assert torch.equal(without, with_autograd.detach())


# --- vmn/lanes.py: the derived lane centres grouped with arrays, against the loop over stations ---

def reference_lane_centres(vector_map, config):
    """derive_lane_centres as first written: station by station into dicts, then runs."""
    from vmn import lanes

    lines = [e for e in vector_map.elements if e.label in lanes.LINE_CLASSES]
    if len(lines) < 2:
        return []
    seg_start, seg_end, seg_line = lanes._segments(lines)
    points, tangents, owner, index = lanes._stations(lines, config.station_spacing)
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    runs = {}
    for side in (1.0, -1.0):
        distance, hit_line = lanes._first_hit(points, side * normals, owner, seg_start, seg_end, seg_line,
                                              tangents, config)
        lane = np.isfinite(distance) & (distance >= config.min_width)
        centres = points + side * normals * (np.where(lane, distance, 0.0)[:, None] / 2)
        for s in np.flatnonzero(lane):
            pair = (min(owner[s], hit_line[s]), max(owner[s], hit_line[s]))
            runs.setdefault(pair, {}).setdefault(int(owner[s]), []).append((index[s], centres[s]))

    def unbroken(items):
        out, current, previous = [], [], None
        for station, point in items:
            if previous is not None and station != previous + 1:
                out.append(np.array(current))
                current = []
            current.append(point)
            previous = station
        return out + [np.array(current)] if current else out

    elements = []
    for (a, b), by_line in sorted(runs.items()):
        drawn_from = max(sorted(by_line), key=lambda line: len(by_line[line]))
        score = min(lines[a].score, lines[b].score)
        for run in unbroken(sorted(by_line[drawn_from], key=lambda item: item[0])):
            if len(run) >= 2 and np.linalg.norm(np.diff(run, axis=0), axis=1).sum() >= config.min_length:
                elements.append(MapElement("centerline", run, score))
    return elements


def test_lane_centres_are_those_of_the_loop_over_stations(synthetic_frames):
    from forecasting.perturb import PERTURBATIONS, perturb
    from vmn.lanes import LaneConfig, derive_lane_centres
    from vmn.protocol import PROTOCOLS, keep_classes

    rng = np.random.default_rng(0)
    maps = [keep_classes(frame.gt_map, PROTOCOLS["paper"]) for frame in synthetic_frames["train"][::4]]
    maps += [keep_classes(perturb(m, name, 0.5, rng), PROTOCOLS["paper"]) for name in PERTURBATIONS for m in maps[:3]]
    maps.append(VectorMap("s/1", [MapElement("divider", [[0.0, 0.0], [1.0, 0.0]]),
                                  MapElement("boundary", [[0.0, 40.0], [1.0, 40.0]])]))   # no lane at all
    found = 0
    for config in (LaneConfig(), LaneConfig(station_spacing=0.7, min_length=1.0),
                   LaneConfig(min_width=1.0, max_width=9.0, min_parallel_cos=0.5)):
        for vector_map in maps:
            expected, derived = reference_lane_centres(vector_map, config), derive_lane_centres(vector_map, config)
            assert [(e.label, e.score, e.points.shape) for e in derived] == \
                   [(e.label, e.score, e.points.shape) for e in expected]
            assert all(d.points.tobytes() == e.points.tobytes() for d, e in zip(derived, expected))
            found += len(derived)
    assert found > 50


def test_the_numbers_do_not_follow_the_thread_count(many_samples, threads):
    """Every part runs on one thread whatever the thread count: a benchmark run that trained its
    forecasters first (at forecast_train.num_threads = 1) and one that loaded shipped ones (at
    torch's default) scored the same models differently in the 7th digit."""
    model = inference_model()
    batch = inference_batch(model, many_samples)
    threads(1)
    one = predict_batch(model, batch, 40)
    threads(2)
    two = predict_batch(model, batch, 40)
    assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1])
    assert torch.get_num_threads() == 2
