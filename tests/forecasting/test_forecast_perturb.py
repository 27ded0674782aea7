import numpy as np
import pytest

from forecast_helpers import frame_with, straight_track, times
from forecasting.map_sources import build_map_source
from forecasting.perturb import PERTURBATIONS, perturb
from vmn.io import write_maps
from vmn.types import MAP_CLASSES, MapElement, VectorMap


def a_map(n=8):
    rng = np.random.default_rng(0)
    elements = []
    for i in range(n):
        start = rng.uniform(-20, 20, 2)
        elements.append(MapElement(("divider", "boundary", "ped_crossing")[i % 3],
                                   np.linspace(start, start + [10.0, 1.0], 6)))
    return VectorMap("s/1", elements)


def degrade(name, strength, seed=3):
    return perturb(a_map(), name, strength, np.random.default_rng(seed))


def displacement(vector_map):
    return np.mean([np.abs(e.points - o.points).mean() for e, o in zip(vector_map.elements, a_map().elements)])


@pytest.mark.parametrize("name", PERTURBATIONS)
def test_seeded(name):
    a, b = degrade(name, 0.5), degrade(name, 0.5)
    assert a.elements == b.elements
    if name != "lateral_shift":  # the shift's only draw is its sign
        assert any(degrade(name, 0.5, seed).elements != a.elements for seed in range(4, 10))


@pytest.mark.parametrize("name", PERTURBATIONS)
def test_zero_strength_is_identity(name):
    assert degrade(name, 0.0).elements == a_map().elements


def test_strength_is_monotone():
    strengths = [0.0, 0.1, 0.3, 0.6, 0.9]
    for seed in range(5):
        moved = [displacement(perturb(a_map(), "vertex_jitter", s, np.random.default_rng(seed))) for s in strengths]
        assert moved == sorted(moved) and moved[-1] > 0
        shifted = [displacement(perturb(a_map(), "lateral_shift", s, np.random.default_rng(seed)))
                   for s in strengths]
        np.testing.assert_allclose(shifted, np.array(strengths) * 0.5)  # |dy| = s, |dx| = 0, mean over both
        kept = [len(perturb(a_map(), "dropout", s, np.random.default_rng(seed)).elements) for s in strengths]
        assert kept == sorted(kept, reverse=True)
        added = [len(perturb(a_map(), "false_positive", s, np.random.default_rng(seed)).elements)
                 for s in strengths]
        assert added == sorted(added) and added[-1] > 8
        flipped = [sum(e.label != o.label for e, o in zip(perturb(a_map(), "class_flip", s,
                                                                  np.random.default_rng(seed)).elements,
                                                          a_map().elements)) for s in strengths]
        assert flipped == sorted(flipped)
        lengths = [sum(np.linalg.norm(np.diff(e.points, axis=0), axis=1).sum()
                       for e in perturb(a_map(), "truncation", s, np.random.default_rng(seed)).elements)
                   for s in strengths]
        assert lengths == sorted(lengths, reverse=True)
    assert len(degrade("dropout", 1.0).elements) == 0
    assert len(degrade("false_positive", 2.0).elements) >= 8 + 15


def test_dropout_keeps_a_subset_and_false_positives_a_superset():
    low, high = degrade("dropout", 0.3), degrade("dropout", 0.7)
    assert all(e in low.elements for e in high.elements)
    low, high = degrade("false_positive", 0.5), degrade("false_positive", 1.5)
    assert low.elements == high.elements[: len(low.elements)]


def test_truncation_keeps_the_fraction():
    line = VectorMap("s/1", [MapElement("divider", [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])])
    [cut] = perturb(line, "truncation", 0.25, np.random.default_rng(0)).elements
    assert np.isclose(np.linalg.norm(np.diff(cut.points, axis=0), axis=1).sum(), 15.0)


def test_bad_perturbations_are_refused():
    with pytest.raises(ValueError, match="unknown 'blur'"):
        degrade("blur", 1.0)
    with pytest.raises(ValueError, match="fraction"):
        degrade("dropout", 1.5)
    with pytest.raises(ValueError, match=">= 0"):
        degrade("vertex_jitter", -1.0)
    with pytest.raises(ValueError, match="finite"):
        degrade("vertex_jitter", float("nan"))


def frames():
    t = times()
    agents = [straight_track("ego", 0, 0, 0, 10.0, t, "ego"), straight_track("a", 0, 3, 0, 10.0, t)]
    return [frame_with(agents, frame_id=f"scene-0000/{i:06d}") for i in range(3)]


def test_map_sources(tmp_path):
    frame = frames()[0]
    assert build_map_source("none")(frame) is None
    assert build_map_source("gt")(frame) is frame.gt_map
    predicted = VectorMap(frame.frame_id, [MapElement("divider", [[0, 0], [1, 0]], 0.4, [0.9, 0.1])])
    path = tmp_path / "pred.jsonl"
    write_maps(path, [predicted])
    source = build_map_source("pred", pred_maps=path)
    assert source(frame).elements == predicted.elements
    with pytest.raises(ValueError, match="no predicted map for frame 'scene-0000/000001'"):
        source(frames()[1])
    with pytest.raises(ValueError, match="needs a predicted-map file"):
        build_map_source("pred")
    with pytest.raises(ValueError, match="needs a perturbation"):
        build_map_source("perturbed")
    with pytest.raises(ValueError, match="unknown 'lidar'"):
        build_map_source("lidar")


def test_pred_noscore_keeps_the_predicted_lines_and_drops_their_scores(tmp_path):
    from forecasting.encoding import encode_maps
    from forecasting.map_sources import forecaster_source
    from forecasting.model import ForecastModelConfig

    frame = frames()[0]
    predicted = VectorMap(frame.frame_id, [MapElement("divider", [[0, 0], [4, 0]], 0.4, [0.9, 0.1]),
                                           MapElement("boundary", [[0, 3], [4, 3]], 0.7)])
    path = tmp_path / "pred.jsonl"
    write_maps(path, [predicted])
    source = build_map_source("pred-noscore", pred_maps=path)
    assert source.name == "pred-noscore" and build_map_source("pred", pred_maps=path).name == "pred"
    certain = source(frame)
    assert [(e.label, e.score, e.point_scores) for e in certain.elements] == [("divider", 1.0, None),
                                                                            ("boundary", 1.0, None)]
    for kept, original in zip(certain.elements, predicted.elements):
        np.testing.assert_array_equal(kept.points, original.points)
    # As the forecaster reads it: the score features (vertex, instance) are 1 where the line is,
    # lane centres derived from those lines included; everything else as with the scores.
    config = ForecastModelConfig(lane_centres="derived", map_classes=("ped_crossing", "divider", "boundary"))
    with_scores = forecaster_source(config, "pred", pred_maps=path)(frame)
    without = forecaster_source(config, "pred-noscore", pred_maps=path)(frame)
    (scored, scored_valid), (plain, plain_valid) = (encode_maps([m], 4, 5) for m in (with_scores, without))
    np.testing.assert_array_equal(scored_valid, plain_valid)
    assert plain[plain_valid][:, :, 4:6].min() == 1.0 and scored[scored_valid][:, :, 4:6].min() < 1.0
    np.testing.assert_array_equal(np.delete(scored, [4, 5], axis=-1), np.delete(plain, [4, 5], axis=-1))
    with pytest.raises(ValueError, match="'pred-noscore' needs a predicted-map file"):
        build_map_source("pred-noscore")


def test_perturbed_source_depends_on_frame_not_order():
    source = build_map_source("perturbed", perturbation="vertex_jitter", strength=0.5, seed=1)
    a, b, c = frames()
    forward = [source(f) for f in (a, b, c)]
    backward = [source(f) for f in (c, b, a)][::-1]
    assert all(x.elements == y.elements for x, y in zip(forward, backward))
    assert forward[0].elements != forward[1].elements  # other frame, other draws
    other_seed = build_map_source("perturbed", perturbation="vertex_jitter", strength=0.5, seed=2)
    assert other_seed(a).elements != forward[0].elements


def _four_class_frame():
    elements = [MapElement("divider", [[-30.0, 0.0], [30.0, 0.0]]),
                MapElement("boundary", [[-30.0, -3.5], [30.0, -3.5]]),
                MapElement("boundary", [[-30.0, 3.5], [30.0, 3.5]]),
                MapElement("centerline", [[-30.0, 1.75], [30.0, 1.75]]),
                MapElement("ped_crossing", [[10.0, -3.0], [14.0, -3.0], [14.0, 3.0], [10.0, 3.0], [10.0, -3.0]])]
    t = times()
    return frame_with([straight_track("ego", 0, 0, 0, 10.0, t, "ego")], elements=elements)


@pytest.mark.parametrize("name, options", [
    ("gt", {}), ("pred", {}),
    *[("perturbed", {"perturbation": p, "strength": 1.0}) for p in PERTURBATIONS]])
@pytest.mark.parametrize("classes", [MAP_CLASSES, ("divider", "boundary")])
def test_every_map_source_hands_out_only_the_classes_of_its_set(tmp_path, name, options, classes):
    frame = _four_class_frame()
    if name == "pred":
        options = {"pred_maps": tmp_path / "pred.jsonl"}
        write_maps(options["pred_maps"], [frame.gt_map])
    for seed in range(5):   # class flips and invented elements draw their classes
        labels = {e.label for e in build_map_source(name, classes=classes, seed=seed, **options)(frame).elements}
        assert labels <= set(classes)
        assert labels or name == "perturbed"   # a dropout or truncation of 1 leaves nothing


@pytest.mark.parametrize("name", ["gt", "perturbed"])
def test_a_forecaster_source_adds_the_lane_centres_it_derives_and_nothing_else(name):
    from forecasting.map_sources import forecaster_source
    from forecasting.model import ForecastModelConfig

    frame = _four_class_frame()
    derived = ForecastModelConfig(map_classes="paper", lane_centres="derived")
    options = {"perturbation": "lateral_shift", "strength": 0.5} if name == "perturbed" else {}
    vector_map = forecaster_source(derived, name, **options)(frame)
    centres = vector_map.of_class("centerline")
    # Derived between the divider and each boundary; the map's own centerline is cut first.
    assert len(centres) == 2
    assert np.ptp([c.points[:, 1].mean() for c in centres]) == pytest.approx(3.5)
    plain = forecaster_source(ForecastModelConfig(map_classes="paper"), name, **options)(frame)
    assert {e.label for e in plain.elements} == set(MAP_CLASSES)


def test_a_forecaster_refuses_a_map_with_a_class_outside_its_set():
    from forecasting.map_sources import forecaster_source
    from forecasting.model import ForecastModelConfig, build
    from forecasting.samples import ForecastDataConfig, extract_samples
    from forecasting.train import collate_for

    frame = _four_class_frame()
    frame.agents.append(straight_track("a", 0, 1.75, 0, 10.0, times()))
    model = build(ForecastModelConfig(map_classes="paper", lane_centres="derived"), 11, 30, True)
    unfiltered = extract_samples([frame], lambda f: f.gt_map)
    assert unfiltered
    with pytest.raises(ValueError, match="class 'centerline' reached a forecaster of the class set divider, boundary"):
        collate_for(build(ForecastModelConfig(map_classes=["divider", "boundary"]), 11, 30, True), unfiltered,
                    ForecastDataConfig())
    cut = extract_samples([frame], forecaster_source(model.config, "gt"))
    assert collate_for(model, cut, ForecastDataConfig())["map"].shape[0] == len(cut)


# ---- coherent (the same error every frame of a scene) against flickering perturbations -------

from forecasting.map_sources import PerturbedMap  # noqa: E402
from forecasting.perturb import COHERENT_PERTURBATIONS, perturb_coherent  # noqa: E402
from vmn.consistency import temporal_consistency  # noqa: E402
from vmn.geometry import clip_polyline  # noqa: E402
from vmn.types import DEFAULT_WINDOW, Window  # noqa: E402

# A static world: a curving road (lines far longer than the window), a crossing, a short stub.
_S = np.linspace(-100.0, 400.0, 251)
_BEND = 0.0008 * np.clip(_S, 0, None) ** 2 / 10
WORLD = [("divider", np.stack([_S, 1.75 + _BEND], axis=1)),
         ("boundary", np.stack([_S, -5.25 + _BEND], axis=1)),
         ("boundary", np.stack([_S, 8.75 + _BEND], axis=1)),
         ("ped_crossing", np.array([[60.0, -5.0], [64.0, -5.0], [64.0, 9.0], [60.0, 9.0], [60.0, -5.0]])),
         ("divider", np.array([[150.0, 12.0], [158.0, 12.5]]))]


def world_frames(count=12, scene="scene-0000", step=11.0):
    """The ego drives along the road's divider; each frame's ground truth is the world cut to its window."""
    out = []
    for k in range(count):
        x = step * k
        y = np.interp(x, _S, 1.75 + _BEND) - 1.75
        yaw = np.arctan2(np.interp(x + 1, _S, _BEND) - np.interp(x - 1, _S, _BEND), 2.0)
        c, s = np.cos(yaw), np.sin(yaw)
        elements = []
        for label, points in WORLD:
            ego = (points - [x, y]) @ np.array([[c, -s], [s, c]])
            for part in clip_polyline(ego, DEFAULT_WINDOW, closed_as_polygon=label == "ped_crossing"):
                elements.append(MapElement(label, part))
        out.append(frame_with([], ego_xy=(x, y), ego_yaw=yaw, elements=elements, frame_id=f"{scene}/{k:06d}"))
    return out


def consistency_of(source, frames):
    truth = [f.gt_map for f in frames]
    return temporal_consistency([source(f) for f in frames], {f.frame_id: f.ego_pose for f in frames}, truth)


@pytest.mark.slow
@pytest.mark.parametrize("name, strength", [("lateral_shift", 0.6), ("vertex_jitter", 0.3), ("dropout", 0.3),
                                            ("class_flip", 0.3)])
def test_coherent_perturbations_of_a_static_scene_do_not_flicker(name, strength):
    frames = world_frames()
    truth = consistency_of(build_map_source("gt"), frames)
    assert truth["persistence"] == 1.0 and truth["displacement"] < 0.01
    coherent = consistency_of(PerturbedMap(name, strength, seed=3, coherent=True), frames)
    flickering = consistency_of(PerturbedMap(name, strength, seed=3), frames)
    control = consistency_of(PerturbedMap(name, strength, seed=3, world_tied=True), frames)
    # The same error every frame: everything persists and nothing moves (a jittered line's ends and
    # the protocol's 100 samples along a part leave a few centimetres).
    assert coherent["persistence"] >= 0.99
    assert coherent["displacement"] < 0.1
    for other in (flickering, control):   # drawn anew every frame, both kinds flicker
        assert other["persistence"] < 0.9 or other["displacement"] > 0.2, other
        # C-AP loses at most a little of a coherent map's AP (a dropped stretch that leaves the view
        # turns a line from a false into a true positive), never more than of a flickering one's.
        assert coherent["mAP"] - coherent["C-mAP"] <= other["mAP"] - other["C-mAP"] + 1e-9
    assert coherent["mAP"] - coherent["C-mAP"] < 0.03
    if name != "vertex_jitter":   # a smooth 0.3 m field keeps every line within the AP thresholds
        assert coherent["mAP"] < 0.9   # still an error


def test_a_coherent_lateral_shift_is_a_flickering_one_drawn_once():
    frames = world_frames(6)
    coherent = PerturbedMap("lateral_shift", 0.5, seed=1, coherent=True)
    shifts = {round(float(coherent(f).elements[0].points[0, 1] - f.gt_map.elements[0].points[0, 1]), 9)
              for f in frames}
    assert len(shifts) == 1 and abs(shifts.pop()) == 0.5
    # world_tied adds nothing to a shift along the ego axis: the control is the flickering draw.
    for f in frames:
        assert (PerturbedMap("lateral_shift", 0.5, seed=1, world_tied=True)(f).elements
                == PerturbedMap("lateral_shift", 0.5, seed=1)(f).elements)


def test_coherent_draws_follow_the_scene_not_the_frame_or_the_order():
    frames = world_frames(4)
    source = PerturbedMap("vertex_jitter", 0.3, seed=1, coherent=True)
    forward = [source(f) for f in frames]
    backward = [source(f) for f in frames[::-1]][::-1]
    assert all(a.elements == b.elements for a, b in zip(forward, backward))
    other_scene = world_frames(1, scene="scene-0001")[0]
    assert source(other_scene).elements != forward[0].elements   # same pose, another scene's field
    assert PerturbedMap("vertex_jitter", 0.3, seed=2, coherent=True)(frames[0]).elements != forward[0].elements


def test_coherent_dropout_drops_the_same_world_stretches_every_frame():
    """What a frame keeps of each line, moved into the world, is the same stretches in every frame
    that sees them; a larger strength keeps a subset."""
    frames = world_frames(8)

    def kept_world(strength):
        source = PerturbedMap("dropout", strength, seed=5, coherent=True)
        return [[e.points @ f.ego_pose[:2, :2].T + f.ego_pose[:2, 3] for e in source(f).elements] for f in frames]

    import shapely

    low, high = kept_world(0.3), kept_world(0.6)
    assert sum(map(len, high)) < sum(map(len, low))
    length = [sum(np.linalg.norm(np.diff(line, axis=0), axis=1).sum() for line in frame) for frame in low]
    assert min(length) < 0.9 * max(length)   # the window shows other stretches as it moves on
    for frame_low, frame_high in zip(low, high):
        kept = shapely.MultiLineString(frame_low)
        for line in frame_high:   # every point kept at 0.6 lies on a stretch kept at 0.3
            assert max(kept.distance(shapely.Point(p)) for p in line) < 1e-6
    inner = Window(DEFAULT_WINDOW.xmin + 1, DEFAULT_WINDOW.xmax - 1, DEFAULT_WINDOW.ymin + 1, DEFAULT_WINDOW.ymax - 1)
    checked = 0
    for k in range(len(frames) - 1):   # what frame k + 1 keeps, frame k kept too where it saw it
        before, pose = shapely.MultiLineString(low[k]), frames[k].ego_pose
        for line in low[k + 1]:
            seen_before = inner.contains((line - pose[:2, 3]) @ pose[:2, :2])
            assert all(before.distance(shapely.Point(p)) < 1e-6 for p in line[seen_before])
            checked += int(seen_before.sum())
    assert checked > 100
    assert all(not source.elements for source in (PerturbedMap("dropout", 1.0, coherent=True)(f) for f in frames))
    for f in frames:
        assert PerturbedMap("dropout", 0.0, coherent=True)(f).elements == f.gt_map.elements


@pytest.mark.parametrize("name", COHERENT_PERTURBATIONS)
def test_coherent_perturbations_at_zero_strength_are_the_identity_and_keep_outlines_closed(name):
    frame = world_frames(6)[5]   # the crossing is in view
    rng = np.random.default_rng(0)
    assert perturb_coherent(frame.gt_map, name, 0.0, rng, frame.ego_pose).elements == frame.gt_map.elements
    for strength in (0.3, 0.9):
        degraded = perturb_coherent(frame.gt_map, name, strength, np.random.default_rng(0), frame.ego_pose)
        assert all(e.is_closed for e in degraded.elements if e.label == "ped_crossing" and name != "class_flip")
        assert all(e.points.shape[0] >= 2 for e in degraded.elements)


def test_perturbations_without_a_coherent_variant_are_refused():
    frame = world_frames(1)[0]
    for name in ("false_positive", "truncation"):
        with pytest.raises(ValueError, match="no coherent variant"):
            PerturbedMap(name, 0.5, coherent=True)
        with pytest.raises(ValueError, match="no coherent variant"):
            perturb_coherent(frame.gt_map, name, 0.5, np.random.default_rng(0), frame.ego_pose)
    with pytest.raises(ValueError, match="4 x 4"):
        perturb_coherent(frame.gt_map, "dropout", 0.5, np.random.default_rng(0), np.eye(3))
    with pytest.raises(ValueError, match="not <scene>/<index>"):
        PerturbedMap("dropout", 0.5, coherent=True)(frame_with([], frame_id="lonely"))


def test_coherent_cell_draws_are_uniform():
    from forecasting.perturb import _hash_uniform

    cells = np.stack(np.meshgrid(np.arange(-50, 50), np.arange(-50, 50)), axis=-1).reshape(-1, 2)
    draws = _hash_uniform(123, 1, cells)
    assert 0.0 <= draws.min() and draws.max() < 1.0
    assert abs(draws.mean() - 0.5) < 0.01 and abs(np.mean(draws < 0.3) - 0.3) < 0.01
    assert np.array_equal(draws, _hash_uniform(123, 1, cells))
    assert abs(np.corrcoef(draws, _hash_uniform(123, 2, cells))[0, 1]) < 0.03


def test_a_connected_forecaster_joins_its_derived_lanes_through_a_junction():
    from forecasting.map_sources import forecaster_view
    from forecasting.model import ForecastModelConfig

    # A two-lane road broken by a 20 m junction whose kerbs end at its mouths.
    road = [MapElement(label, [[x0, y], [x1, y]]) for x0, x1 in ((-30.0, -10.0), (10.0, 30.0))
            for label, y in (("boundary", -3.5), ("divider", 0.0), ("boundary", 3.5))]
    vector_map = VectorMap("scene-0000/000000", road)
    derived = forecaster_view(vector_map, ForecastModelConfig(map_classes="paper", lane_centres="derived"))
    connected = forecaster_view(vector_map, ForecastModelConfig(map_classes="paper", lane_centres="derived_connected"))
    assert len(derived.of_class("centerline")) == 4
    through = connected.of_class("centerline")[4:]
    assert through and all(c.points[:, 0].min() >= -10.0 - 1e-9 and c.points[:, 0].max() <= 10.0 + 1e-9
                           for c in through)
    assert ForecastModelConfig(lane_centres="derived_connected").lane_config.connect_ends
    assert not ForecastModelConfig(lane_centres="derived").lane_config.connect_ends


def test_element_length_cuts_long_elements_after_the_lanes_are_derived():
    from forecasting.map_sources import forecaster_view
    from forecasting.model import ForecastModelConfig

    # A 60 m road (kerbs and a divider) with a predicted crossing of 8 m and vertex scores.
    road = [MapElement(label, [[-30.0, y], [30.0, y]]) for label, y in
            (("boundary", -3.5), ("divider", 0.0), ("boundary", 3.5))]
    crossing = MapElement("ped_crossing", [[5.0, -3.0], [5.0, 3.0], [7.0, 3.0]], 0.7, [0.2, 0.4, 0.6])
    vector_map = VectorMap("scene-0000/000000", road + [crossing])
    whole = forecaster_view(vector_map, ForecastModelConfig(map_classes="paper", lane_centres="derived"))
    cut = forecaster_view(vector_map, ForecastModelConfig(map_classes="paper", lane_centres="derived",
                                                          element_length=25.0))
    for label in ("boundary", "divider", "centerline"):   # 60 m lines -> 3 pieces of 20 m each
        assert len(cut.of_class(label)) == 3 * len(whole.of_class(label)) > 0
        assert all(abs(np.linalg.norm(np.diff(e.points, axis=0), axis=1).sum() - 20.0) < 1e-6
                   for e in cut.of_class(label))
    assert cut.of_class("ped_crossing") == [crossing]     # short enough: left whole, scores and all
    halves = forecaster_view(vector_map, ForecastModelConfig(map_classes="paper", element_length=4.0))
    first, second = halves.of_class("ped_crossing")
    assert first.score == second.score == 0.7
    np.testing.assert_allclose(first.points, [[5.0, -3.0], [5.0, 1.0]])
    np.testing.assert_allclose(first.point_scores, [0.2, 0.4 * 4 / 6 + 0.2 * 2 / 6])
    np.testing.assert_allclose(second.point_scores, [first.point_scores[-1], 0.4, 0.6])
    assert halves.window == vector_map.window and halves.frame_id == vector_map.frame_id
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="forecast_model.element_length"):
            ForecastModelConfig(element_length=bad)
