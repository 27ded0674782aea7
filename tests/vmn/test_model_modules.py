"""VectorMapNet modules: shapes, geometry, deformable attention, matching, tokens, decoding."""
import dataclasses
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_model_helpers import tiny_model_config  # noqa: E402
from vmn.config import ConfigError
from vmn.model.backbone import ImageEncoder
from vmn.model.config import CameraConfig, DetectorConfig, model_config
from vmn.model.deformable import MultiScaleDeformableAttention, deformable_sample
from vmn.model.detector import MapElementDetector
from vmn.model.generator import PolylineGenerator, augment_vertices, keypoint_tokens, local_mean, polyline_from_tokens
from vmn.model.ipm import project_to_cameras
from vmn.model.matcher import HungarianMatcher, keypoint_boxes, pairwise_giou
from vmn.model.pillars import PillarEncoder
from vmn.model.synthetic import toy_frames
from vmn.model.vectormapnet import VectorMapNet
from vmn.tokens import EOS

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def frames():
    return toy_frames(2, seed=3, n_ground=2000)


def test_image_encoder_shapes():
    encoder = ImageEncoder(CameraConfig(layers=(1, 1, 1), widths=(8, 16, 32), neck_channels=16, neck_stride=8))
    out = encoder(torch.randn(3, 3, 64, 96))
    assert out.shape == (3, 16, 8, 12)


def test_projection_of_a_point_ahead_of_a_forward_camera():
    # Forward camera at the ego origin, 1.5 m up, looking along +x: ego (10, 0, 1.5) is the image centre.
    cam_to_ego = torch.eye(4)
    cam_to_ego[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    cam_to_ego[2, 3] = 1.5
    K = torch.tensor([[50.0, 0, 40], [0, 50, 30], [0, 0, 1]])
    points = torch.tensor([[10.0, 0.0, 1.5], [10.0, 2.0, 1.5], [-10.0, 0.0, 1.5]])
    grid, visible = project_to_cameras(points, K[None, None], cam_to_ego[None, None], (60, 80))
    assert torch.allclose(grid[0, 0, 0], torch.zeros(2), atol=1e-6)
    # 2 m to the left at 10 m depth: u = 40 - 50 * 0.2 = 30 px -> normalized 2 * 30 / 80 - 1
    assert torch.allclose(grid[0, 0, 1], torch.tensor([2 * 30 / 80 - 1, 0.0]), atol=1e-6)
    assert visible[0, 0].tolist() == [True, True, False]   # behind the camera is not seen


def test_ipm_averages_over_the_cameras_that_see_a_cell():
    from vmn.model.ipm import IPM
    forward = torch.eye(4)
    forward[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    forward[2, 3] = 1.5
    K = torch.tensor([[20.0, 0, 40], [0, 20, 30], [0, 0, 1]])           # wide: 126 degrees across
    ipm = IPM(1, 4, (0.0,), (-30.0, 30.0, -15.0, 15.0), (10, 20), (60, 80))
    features = torch.stack([torch.full((1, 6, 8), 1.0), torch.full((1, 6, 8), 3.0)])[None]   # [1, 2, 1, 6, 8]
    cameras = torch.stack([forward, forward])[None]
    bev = ipm.sample(features, K.expand(1, 2, 3, 3), cameras)[0, 0]     # [10, 20]; columns follow x
    assert torch.allclose(bev[5, 15], torch.tensor(2.0))               # ahead, seen by both: the mean
    assert bev[5, 2] == 0.0                                             # behind: no camera sees it
    assert ipm(features, K.expand(1, 2, 3, 3), cameras).shape == (1, 4, 10, 20)


def test_pillars_scatter_max_matches_a_manual_max():
    config = tiny_model_config().lidar
    encoder = PillarEncoder(config, (-30.0, 30.0, -15.0, 15.0), (200, 100)).eval()
    # Three points in one pillar (cell x 100, y 50) of frame 1, one point elsewhere in frame 0.
    points = torch.tensor([[0.05, 0.05, 0.0, 0.5], [0.1, 0.2, 0.3, 0.9], [0.25, 0.1, -0.2, 0.1],
                           [-20.0, 5.0, 0.0, 0.2]])
    batch = torch.tensor([1, 1, 1, 0])
    canvas = encoder(points, batch, 2)
    assert canvas.shape == (2, config.pointnet_channels, 100, 200)
    assert (canvas[1].abs().sum(0) > 0).sum() <= 1 and (canvas[0].abs().sum(0) > 0).sum() <= 1
    mean = points[:3, :3].mean(0)
    centre = torch.tensor([0.15, 0.15])
    scale = torch.tensor([30.0, 15.0, 0.5])
    features = torch.cat([points[:3, :3] / scale, points[:3, 3:], points[:3, :3] - mean, points[:3, :2] - centre], 1)
    expected = encoder.pointnet(features).max(dim=0).values
    assert torch.allclose(canvas[1, :, 50, 100], expected, atol=1e-5)


@pytest.mark.parametrize("modality", ["camera", "lidar", "fusion"])
def test_bev_extractor_shapes(frames, modality):
    config = tiny_model_config(modality, bev_levels=2)
    model = VectorMapNet(config)
    levels = model.bev(model.encoder(frames))
    assert [tuple(level.shape) for level in levels] == [(2, 32, 25, 50), (2, 32, 13, 25)]


def test_a_fusion_model_without_cameras_sees_zero_camera_features(frames):
    """``without_cameras``: the images no longer matter, and the fused input's camera half is 0."""
    model = VectorMapNet(tiny_model_config("fusion")).eval()
    batch = model.encoder(frames)
    with torch.no_grad():
        with_images = model.bev(batch)[0]
        model.without_cameras()
        blind = model.bev(batch)[0]
        batch.images.normal_()
        assert torch.equal(model.bev(batch)[0], blind)
        lidar = model.bev.lidar(batch.points, batch.point_batch, len(batch))
        camera_zeros = torch.zeros(len(batch), model.bev.camera.out_channels, *lidar.shape[2:])
        assert torch.allclose(blind, model.bev.fuse(torch.cat([camera_zeros, lidar], dim=1)))
    assert not torch.allclose(blind, with_images)
    with pytest.raises(ValueError, match="fusion model's switch"):
        VectorMapNet(tiny_model_config("lidar")).without_cameras()


def test_camera_modality_without_images_is_a_clear_error():
    config = tiny_model_config("camera")
    frame = toy_frames(1, cameras=False)[0]
    with pytest.raises(ValueError, match="needs camera images"):
        VectorMapNet(config).encoder([frame])


def _naive_deformable(values, locations, weights):
    """Bilinear sampling point by point (align_corners=False, zero padding), for reference."""
    B, Q, heads, L, P, _ = locations.shape
    head_dim = values[0].shape[2]
    out = torch.zeros(B, Q, heads, head_dim)
    for b, q, h, level, p in itertools.product(range(B), range(Q), range(heads), range(L), range(P)):
        value = values[level][b, h]                                   # [hd, H, W]
        H, W = value.shape[1:]
        x = locations[b, q, h, level, p, 0] * W - 0.5
        y = locations[b, q, h, level, p, 1] * H - 0.5
        x0, y0 = math.floor(float(x)), math.floor(float(y))
        sample = torch.zeros(head_dim)
        for xi, yi in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
            if 0 <= xi < W and 0 <= yi < H:
                sample += value[:, yi, xi] * (1 - abs(x - xi)) * (1 - abs(y - yi))
        out[b, q, h] += weights[b, q, h, level, p] * sample
    return out.reshape(B, Q, heads * head_dim)


def test_deformable_sampling_matches_a_naive_loop():
    torch.manual_seed(0)
    B, Q, heads, hd, P = 2, 3, 2, 4, 3
    values = [torch.randn(B, heads, hd, 5, 7), torch.randn(B, heads, hd, 3, 4)]
    locations = torch.rand(B, Q, heads, 2, P, 2) * 1.2 - 0.1       # some points fall outside the map
    weights = torch.rand(B, Q, heads, 2, P).flatten(3).softmax(-1).view(B, Q, heads, 2, P)
    assert torch.allclose(deformable_sample(values, locations, weights),
                          _naive_deformable(values, locations, weights), atol=1e-5)


def test_deformable_attention_shapes():
    attention = MultiScaleDeformableAttention(32, 4, 2, 3)
    out = attention(torch.randn(2, 7, 32), torch.rand(2, 7, 2), [torch.randn(2, 32, 6, 10), torch.randn(2, 32, 3, 5)])
    assert out.shape == (2, 7, 32)


@pytest.mark.parametrize("keypoint,k", [("bbox", 2), ("sme", 3), ("extreme", 4)])
def test_detector_shapes_and_aux_outputs(keypoint, k):
    config = tiny_model_config(keypoint=keypoint, bev_levels=2)
    detector = MapElementDetector(config)
    outputs = detector([torch.randn(2, 32, 25, 50), torch.randn(2, 32, 13, 25)])
    assert len(outputs) == config.detector.layers
    for out in outputs:
        assert out["logits"].shape == (2, 10, 3)
        assert out["keypoints"].shape == (2, 10, k, 2)
        assert 0 <= out["keypoints"].min() and out["keypoints"].max() <= 1


def test_giou_golden_values():
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[0.0, 0.0, 1.0, 1.0], [0.5, 0.0, 1.5, 1.0], [2.0, 0.0, 3.0, 1.0]])
    giou = pairwise_giou(a, b)[0]
    # identical: 1; half overlap: IoU 1/3, hull = union; disjoint 1 apart: 0 - (3 - 2) / 3
    assert torch.allclose(giou, torch.tensor([1.0, 1 / 3, -1 / 3]), atol=1e-6)
    boxes = keypoint_boxes(torch.tensor([[[0.2, 0.5], [0.6, 0.5]]]))   # a flat line still has an area
    assert (boxes[:, 3] > boxes[:, 1]).all()


def test_matcher_agrees_with_brute_force():
    rng = torch.Generator().manual_seed(1)
    matcher = HungarianMatcher(DetectorConfig(), (60.0, 30.0))
    for trial in range(20):
        N, E = 5, int(torch.randint(1, 5, (1,), generator=rng))
        logits = torch.randn(N, 3, generator=rng)
        kps = torch.rand(N, 2, 2, generator=rng)
        labels = torch.randint(0, 3, (E,), generator=rng)
        gt = torch.rand(E, 2, 2, generator=rng)
        cost = matcher.cost(logits, kps, labels, gt)
        rows, cols = matcher.match(logits, kps, labels, gt)
        assert sorted(cols.tolist()) == list(range(E))
        best = min(sum(cost[p, j] for j, p in enumerate(perm)) for perm in itertools.permutations(range(N), E))
        assert float(cost[rows, cols].sum()) == pytest.approx(float(best), rel=1e-5, abs=1e-5)


def test_targets_round_trip_through_tokens(frames):
    config = tiny_model_config(max_vertices=40)
    encoder = VectorMapNet(config).encoder
    for frame in frames:
        targets = encoder.targets(frame)
        for element, tokens, length in zip(frame.gt_map.elements, targets.tokens, targets.lengths):
            vertices = encoder.vertices(element.points)
            decoded = encoder.grid.decode(tokens[:length].numpy())
            assert decoded.shape == vertices.shape
            assert np.abs(decoded - vertices).max() <= 0.15 + 1e-9    # half a 0.3 m cell
            assert (tokens[length:] == EOS).all()
    kp = keypoint_tokens(torch.tensor([[[0.0, 0.0], [1.0, 1.0]]]), (200, 100))
    assert kp.tolist() == [[[1, 1], [200, 100]]]


def test_generator_masks_eos_to_x_steps_after_two_vertices():
    config = tiny_model_config()
    generator = PolylineGenerator(config)
    allowed = generator.allowed
    assert not allowed[1::2, EOS].any()                  # never at a y step
    assert not allowed[0, EOS] and not allowed[2, EOS]   # a line has at least two vertices
    assert allowed[4::2, EOS].all()
    assert allowed[-1].sum() == 1 and allowed[-1, EOS]   # the last step must end the line
    n, T = 3, generator.max_tokens
    logits = generator(torch.randn(2, 32, 25, 50), torch.tensor([0, 1, 1]), torch.tensor([0, 1, 2]),
                       torch.rand(n, 2, 2), torch.randint(1, 100, (n, T)))
    assert logits.shape == (n, T, 201)
    assert torch.isinf(logits[:, 1, EOS]).all() and torch.isfinite(logits[:, 4, EOS]).all()


def test_vertex_noise_touches_only_vertices():
    torch.manual_seed(0)
    tokens = torch.tensor([[50, 40, 60, 45, 70, 50, 0, 0, 0]])
    lengths = torch.tensor([7])
    assert torch.equal(augment_vertices(tokens, lengths, 0.0, 3.0, (200, 100)), tokens)
    noisy = augment_vertices(tokens, lengths, 1.0, 3.0, (200, 100))
    assert not torch.equal(noisy[:, :6], tokens[:, :6])
    assert torch.equal(noisy[:, 6:], tokens[:, 6:])
    assert (noisy[:, :6] >= 1).all()


def test_padding_past_the_longest_line_changes_no_logit():
    """The model trims a batch's tokens to its longest line; the steps kept must be unchanged."""
    torch.manual_seed(0)
    generator = PolylineGenerator(tiny_model_config(max_vertices=10)).eval()
    tokens = torch.zeros(2, generator.max_tokens, dtype=torch.int64)
    tokens[0, :6] = torch.tensor([10, 20, 30, 40, 50, 60])
    tokens[1, :4] = torch.tensor([15, 25, 35, 45])
    args = (torch.randn(1, 32, 25, 50), torch.tensor([0, 0]), torch.tensor([0, 2]), torch.rand(2, 2, 2))
    full = generator(*args, tokens)
    trimmed = generator(*args, tokens[:, :7])
    assert torch.allclose(full[:, :7], trimmed, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("memory", ["box", "full"])
def test_cached_decoding_gives_the_same_greedy_tokens(memory):
    torch.manual_seed(0)
    config = tiny_model_config(memory=memory, max_vertices=10)
    config.generator.vertex_window = 4
    generator = PolylineGenerator(config).eval()
    bev = torch.randn(2, 32, 25, 50)
    batch_index = torch.tensor([0, 0, 1, 1, 1])
    labels = torch.tensor([0, 1, 2, 1, 0])
    keypoints = torch.rand(5, 2, 2)
    cached = generator.generate(bev, batch_index, labels, keypoints, use_cache=True)
    plain = generator.generate(bev, batch_index, labels, keypoints, use_cache=False)
    assert torch.equal(cached[0], plain[0])
    assert torch.allclose(cached[1], plain[1], atol=1e-5)
    assert torch.allclose(cached[2], plain[2], atol=1e-6)
    for tokens, probs, coordinates in zip(*cached):
        pairs, scores = polyline_from_tokens(tokens, probs)
        assert len(pairs) >= 2 and scores.shape == (len(pairs),) and ((scores > 0) & (scores <= 1)).all()
        refined, _ = polyline_from_tokens(tokens, probs, coordinates)
        assert refined.shape == pairs.shape and (refined - pairs).abs().max() <= 4
        assert not torch.equal(refined, pairs.double())


def test_local_mean_by_hand():
    # vocab 0 (EOS) .. 6; the choice 3 with window 1 averages tokens 2..4: (2*.1 + 3*.5 + 4*.3) / .9
    p = torch.tensor([[0.05, 0.0, 0.1, 0.5, 0.3, 0.0, 0.05],
                      [0.6, 0.1, 0.1, 0.1, 0.05, 0.05, 0.0]])
    mean = local_mean(p, torch.tensor([3, 0]), window=1)
    assert mean.dtype == torch.float64
    assert mean[0].item() == pytest.approx((2 * 0.1 + 3 * 0.5 + 4 * 0.3) / 0.9)
    assert mean[1].item() == 0.0                                   # EOS stays EOS
    assert torch.equal(local_mean(p, torch.tensor([3, 5]), window=0), torch.tensor([3.0, 5.0], dtype=torch.float64))
    # a window reaching EOS ignores its mass: choice 1, window 2 averages tokens 1..3 only
    assert local_mean(p, torch.tensor([1, 1]), window=2)[1].item() == pytest.approx((0.1 + 0.2 + 0.3) / 0.3)


def test_top_p_sampling_is_seeded_and_tiny_p_is_greedy():
    torch.manual_seed(0)
    generator = PolylineGenerator(tiny_model_config(max_vertices=6)).eval()
    args = (torch.randn(1, 32, 25, 50), torch.tensor([0, 0]), torch.tensor([0, 1]), torch.rand(2, 2, 2))
    a = generator.generate(*args, greedy=False, top_p=0.9, rng=torch.Generator().manual_seed(5))[0]
    b = generator.generate(*args, greedy=False, top_p=0.9, rng=torch.Generator().manual_seed(5))[0]
    assert torch.equal(a, b)
    greedy = generator.generate(*args)[0]
    nucleus = generator.generate(*args, greedy=False, top_p=1e-6, rng=torch.Generator().manual_seed(5))[0]
    assert torch.equal(greedy, nucleus)


def test_model_loss_and_prediction_shapes(frames):
    torch.manual_seed(0)
    model = VectorMapNet(tiny_model_config("fusion", bev_levels=2))
    loss, terms = model(model.encoder(frames))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(terms) == {"det", "cls", "reg", "iou", "gen"}
    loss.backward()
    model.config.detector.score_threshold = 0.0   # an untrained model: keep every query
    maps = model.eval().predict_batch(model.encoder(frames))
    assert [m.frame_id for m in maps] == [f.frame_id for f in frames]
    assert all(len(m.elements) == model.config.detector.num_queries for m in maps)
    element = maps[0].elements[0]
    assert element.point_scores.shape == (len(element.points),)


def test_unknown_or_bad_config_values_are_refused():
    with pytest.raises(ConfigError, match="unknown key 'layerz'"):
        model_config({"detector": {"layerz": 3}})
    with pytest.raises(ConfigError, match="modality"):
        model_config({"modality": "radar"})
    with pytest.raises(ConfigError, match="keypoint"):
        model_config({"detector": {"keypoint": "corners"}})
    with pytest.raises(ConfigError, match="vertex_window"):
        model_config({"generator": {"vertex_window": -1}})
    with pytest.raises(ConfigError, match="extent_tau"):
        model_config({"detector": {"extent_tau": -1.0}})


def test_extent_score_by_hand():
    """The line's box runs (0, 0)-(4, 2), its keypoints' (1, 0)-(4, 3): corner gaps 1, 0, 0, 1 m,
    mean 0.5 m, so tau = 2 m scales the score by exp(-0.25); tau = 0 leaves it alone."""
    from vmn.model.vectormapnet import extent_score
    points = np.array([[0.0, 0.0], [2.0, 1.0], [4.0, 2.0]])
    keypoints = np.array([[1.0, 0.0], [4.0, 3.0]])
    assert extent_score(0.8, points, keypoints, 2.0) == pytest.approx(0.8 * np.exp(-0.25))
    assert extent_score(0.8, points, keypoints, 0.0) == 0.8
    assert extent_score(0.8, points, np.array([[0.0, 2.0], [4.0, 0.0]]), 2.0) == pytest.approx(0.8)


@pytest.mark.parametrize("name", ["default", pytest.param("paper", marks=pytest.mark.slow)])
def test_presets_build_and_run_a_forward_pass(frames, name):
    """The paper preset (37 M parameters, BEV at 200 x 100, full generator memory) takes ~30 s on a CPU."""
    from test_model_helpers import preset
    config = model_config(preset(name)["map_model"])
    if name == "paper":
        config.camera = dataclasses.replace(config.camera, image_size=(64, 96))   # reduced image size
    torch.manual_seed(0)
    model = VectorMapNet(config)
    loss, terms = model(model.encoder(frames[:1]))
    assert torch.isfinite(loss)
    maps = model.eval().predict_batch(model.encoder(frames[:1]))
    assert maps[0].frame_id == frames[0].frame_id


def test_frames_without_map_elements_or_lidar_points_still_train():
    from vmn.types import VectorMap
    frames = toy_frames(2, seed=4, n_ground=500)
    for frame in frames:
        frame.gt_map = VectorMap(frame.frame_id, [])
    frames[0].lidar = np.zeros((0, 4), dtype=np.float32)
    model = VectorMapNet(tiny_model_config("fusion"))
    loss, terms = model(model.encoder(frames))
    loss.backward()
    assert torch.isfinite(loss) and terms["gen"] == 0.0 and terms["reg"] == 0.0
    assert all(p.grad is not None for p in model.generator.parameters())
