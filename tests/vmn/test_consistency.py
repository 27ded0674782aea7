"""Temporal consistency (vmn/consistency.py): hand-checked golden cases and properties."""
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vmn.consistency import scene_sequences, split_frame_id, temporal_consistency
from vmn.geometry import clip_polyline
from vmn.metrics import map_ap
from vmn.types import DEFAULT_WINDOW, MapElement, VectorMap

# A straight road along world x: a divider and two boundaries far longer than the window, and
# a crossing; frames 12 m apart.
ROAD = [("divider", [[-200.0, 1.75], [400.0, 1.75]]),
        ("boundary", [[-200.0, -5.25], [400.0, -5.25]]),
        ("boundary", [[-200.0, 8.75], [400.0, 8.75]]),
        ("ped_crossing", [[40.0, -5.0], [44.0, -5.0], [44.0, 8.5], [40.0, 8.5], [40.0, -5.0]])]


def pose(x, y=0.0, yaw=0.0):
    out = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = [x, y]
    return out


def seen(world, world_from_ego, frame_id, shift=(0.0, 0.0), score=1.0):
    """The world elements as the frame sees them: in its ego frame, clipped to its window, moved by
    ``shift`` (m, ego frame) after the clip."""
    rotation, translation = world_from_ego[:2, :2], world_from_ego[:2, 3]
    elements = []
    for label, points in world:
        ego = (np.asarray(points) - translation) @ rotation
        closed = np.array_equal(ego[0], ego[-1])
        for part in clip_polyline(ego, DEFAULT_WINDOW, closed_as_polygon=closed):
            elements.append(MapElement(label, part + np.asarray(shift), score))
    return VectorMap(frame_id, elements)


def drive(count=5, scene="scene-0000", step=12.0, turn=0.0):
    """Frame ids and poses of an ego driving along the road (turning by ``turn`` rad a frame)."""
    return {f"{scene}/{k:06d}": pose(step * k, 0.2 * k * (turn != 0), turn * k) for k in range(count)}


def maps_of(world, poses, shift=lambda k: (0.0, 0.0), score=lambda k: 1.0):
    return [seen(world, p, frame_id, shift(k), score(k)) for k, (frame_id, p) in enumerate(poses.items())]


def test_frame_ids_give_scenes_in_index_order():
    assert split_frame_id("scene-0007/000012") == ("scene-0007", 12)
    assert split_frame_id("log/a/1700000000123") == ("log/a", 1700000000123)
    assert scene_sequences(["b/10", "a/2", "b/9", "a/1"]) == {"b": ["b/9", "b/10"], "a": ["a/1", "a/2"]}
    for bad in ("frame7", "/3", "scene/"):
        with pytest.raises(ValueError, match="not <scene>/<index>"):
            split_frame_id(bad)


@pytest.mark.parametrize("turn", [0.0, 0.02])
def test_a_static_map_scores_perfect(turn):
    """The same world elements every frame, the ego moving (and turning): nothing flickers."""
    poses = {**drive(6, "scene-0000", turn=turn), **drive(4, "scene-0001", step=8.0, turn=turn)}
    truth = maps_of(ROAD, poses)
    result = temporal_consistency(truth, poses, truth)
    assert result["persistence"] == 1.0
    assert result["displacement"] == pytest.approx(0.0, abs=1e-6)
    assert result["num_pairs"] == 5 + 3 and result["num_scenes"] == 2
    for label, entry in result["per_class"].items():
        assert entry["persistence"] == 1.0 and entry["num_parts"] > 0, label
        assert entry["C-AP"] == entry["AP"] == 1.0
    assert result["C-mAP"] == result["mAP"] == 1.0
    assert result["ground_truth"]["persistence"] == 1.0


def test_a_static_but_wrong_map_keeps_its_ap_as_c_ap():
    """A map wrong the same way every frame (every line 0.7 m to the left in the world, one
    invented line): its AP is below 1, and C-AP equals it: wrong, but not flickering."""
    poses = drive(6, turn=0.02)
    wrong = [(label, np.asarray(points) + [0.0, 0.7]) for label, points in ROAD]
    wrong.append(("divider", [[-200.0, 5.25], [400.0, 5.25]]))
    truth, preds = maps_of(ROAD, poses), maps_of(wrong, poses, score=lambda k: 0.8)
    result = temporal_consistency(preds, poses, truth)
    assert result["persistence"] == 1.0 and result["displacement"] == pytest.approx(0.0, abs=1e-6)
    reference = map_ap(preds, truth)
    assert result["mAP"] == pytest.approx(reference["mAP"]) and result["mAP"] < 1.0
    for label, entry in result["per_class"].items():
        assert entry["AP"] == pytest.approx(reference["per_class"][label]["AP"])
        assert entry["C-AP"] == entry["AP"]
        assert entry["by_threshold"]["0.5"]["AP"] == pytest.approx(reference["per_class"][label]["0.5"])


LINES = ROAD[:3]   # lines parallel to the motion: a sideways shift moves them by exactly its size


@pytest.mark.parametrize("offset, threshold, displacement", [(0.2, 1.0, 0.4), (0.45, 1.0, 0.9), (0.6, 1.5, 1.2)])
def test_a_map_jittered_sideways_every_frame_scores_twice_the_offset(offset, threshold, displacement):
    """Frame k shifted by +d (k even) or -d (k odd) along ego y: consecutive frames are 2 d apart."""
    poses = drive(5)
    preds = maps_of(LINES, poses, shift=lambda k: (0.0, offset if k % 2 == 0 else -offset))
    result = temporal_consistency(preds, poses, threshold=threshold)
    assert result["persistence"] == 1.0
    assert result["displacement"] == pytest.approx(displacement, abs=1e-6)
    assert result["per_class"]["divider"]["displacement"] == pytest.approx(displacement, abs=1e-6)
    assert result["mAP"] is None and result["ground_truth"] is None   # no ground truth given


def test_jitter_beyond_the_threshold_breaks_every_track():
    """d = 0.6 m: each frame is 1.2 m from the next, beyond the 1.0 m threshold, so nothing persists.
    Against the truth every line is 0.6 m off: a false positive at 0.5 m, a true positive at 1.0
    and 1.5 m, so AP = (0 + 1 + 1) / 3. Under C-AP only the first frame's true positives stay (their
    ground truth has no predecessor); frame 0 ranks first (score 0.9), so at 1.0 and 1.5 m the
    curve reaches recall 1/5 at precision 1: C-AP = (0 + 1/5 + 1/5) / 3."""
    poses = drive(5)
    truth = maps_of(LINES, poses)
    preds = maps_of(LINES, poses, shift=lambda k: (0.0, 0.6 if k % 2 == 0 else -0.6),
                    score=lambda k: 0.9 if k == 0 else 0.5)
    result = temporal_consistency(preds, poses, truth)
    assert result["persistence"] == 0.0 and result["displacement"] is None
    assert result["per_class"]["ped_crossing"]["AP"] is None   # no crossing in the truth
    for entry in (result["per_class"][label] for label in ("divider", "boundary")):
        assert entry["AP"] == pytest.approx(2 / 3)
        assert entry["C-AP"] == pytest.approx(2 / 15)
    # Within the threshold (d = 0.45 m, 0.9 m apart) the tracks hold, and C-AP = AP (= 1: 0.45 m
    # is within every AP threshold).
    preds = maps_of(LINES, poses, shift=lambda k: (0.0, 0.45 if k % 2 == 0 else -0.45))
    result = temporal_consistency(preds, poses, truth)
    assert result["persistence"] == 1.0 and result["C-mAP"] == result["mAP"] == 1.0


STEADY = ("divider", [[-200.0, 1.75], [400.0, 1.75]])
HERE = ("divider", [[-200.0, 5.25], [400.0, 5.25]])
THERE = ("divider", [[-200.0, -5.25], [400.0, -5.25]])


def test_an_element_in_alternate_frames_halves_persistence():
    """Every frame has two dividers: one steady, the other at one place in even frames and at
    another in odd ones. Of each frame's two elements one persists: persistence 1/2."""
    poses = drive(5)
    preds = [seen([STEADY, HERE if k % 2 == 0 else THERE], p, frame_id) for k, (frame_id, p) in
             enumerate(poses.items())]
    result = temporal_consistency(preds, poses)
    assert result["persistence"] == 0.5
    assert result["num_parts"] == 8 and result["num_persisting"] == 4
    assert result["displacement"] == pytest.approx(0.0, abs=1e-6)
    # The same element in frames 0, 2, 4 only, beside the steady one: pairs (0, 1) and (2, 3) have
    # two elements of which one persists, pairs (1, 2) and (3, 4) one, which does: 4 of 6.
    preds = [seen([STEADY] + ([HERE] if k % 2 == 0 else []), p, frame_id) for k, (frame_id, p) in
             enumerate(poses.items())]
    assert temporal_consistency(preds, poses)["persistence"] == pytest.approx(4 / 6)


def test_a_detection_that_flickers_loses_its_true_positives_after_a_miss():
    """Truth: two dividers every frame (10 elements in 5 frames). Predictions: the steady one every
    frame (score 0.9), the other in frames 0, 2, 4 (score 0.5). AP: 8 true positives of 10, no false
    positive: 0.8. C-AP: in frames 2 and 4 the other's ground truth was missed the frame before,
    so those two turn false positives and rank last: recall 6/10 at precision 1, 0.6."""
    poses = drive(5)
    truth = [seen([STEADY, HERE], p, frame_id) for frame_id, p in poses.items()]
    preds = [VectorMap(frame_id, [MapElement("divider", e.points, 0.9 if e.points[0, 1] < 2 else 0.5)
                                  for e in seen([STEADY] + ([HERE] if k % 2 == 0 else []), p, frame_id).elements])
             for k, (frame_id, p) in enumerate(poses.items())]
    entry = temporal_consistency(preds, poses, truth)["per_class"]["divider"]
    assert entry["AP"] == pytest.approx(0.8) and entry["C-AP"] == pytest.approx(0.6)
    for value in entry["by_threshold"].values():
        assert value == {"AP": pytest.approx(0.8), "C-AP": pytest.approx(0.6)}


def test_only_the_part_both_windows_see_counts():
    """Ego 20 m forward: frame 0's window covers world x in [-30, 30], frame 1's [-10, 50]. A
    divider at world x in [-28, -15] is seen by frame 0 alone and does not count; one at x in
    [20, 40] counts only its part in [20, 30] (10 m), which persists."""
    poses = {"s/0": pose(0.0), "s/1": pose(20.0)}
    world = [("divider", [[-28.0, 3.0], [-15.0, 3.0]]), ("divider", [[20.0, -3.0], [40.0, -3.0]])]
    maps = maps_of(world, poses)
    assert len(maps[0].elements) == 2 and len(maps[1].elements) == 1
    result = temporal_consistency(maps, poses)
    assert result["num_parts"] == 1 and result["persistence"] == 1.0
    # Frame 1 without the second divider: the part frame 0 shows of it no longer persists.
    maps[1] = VectorMap("s/1", [])
    assert temporal_consistency(maps, poses)["persistence"] == 0.0
    # A part shorter than min_length after the cut is left out: the overlap holds 10 m of it.
    assert temporal_consistency(maps, poses, min_length=10.5)["num_parts"] == 0


def test_refuses_what_it_cannot_judge():
    poses = drive(2)
    maps = maps_of(LINES, poses)
    with pytest.raises(ValueError, match="no ego pose for frame 'scene-0000/000001'"):
        temporal_consistency(maps, {"scene-0000/000000": poses["scene-0000/000000"]})
    with pytest.raises(ValueError, match="4 x 4"):
        temporal_consistency(maps, {k: np.eye(3) for k in poses})
    with pytest.raises(ValueError, match="frame ids do not match"):
        temporal_consistency(maps, poses, maps[:1])
    with pytest.raises(ValueError, match="threshold"):
        temporal_consistency(maps, poses, threshold=0.0)
    with pytest.raises(ValueError, match="unknown metric"):
        temporal_consistency(maps, poses, metric="hausdorff")
    with pytest.raises(ValueError, match="not <scene>/<index>"):
        temporal_consistency([VectorMap("frame", [])], {"frame": np.eye(4)})
    with pytest.raises(ValueError, match="duplicate"):
        temporal_consistency(maps + maps[:1], poses)


def test_frechet_and_a_lone_frame():
    poses = drive(3)
    truth = maps_of(ROAD, poses)
    result = temporal_consistency(truth, poses, truth, metric="frechet")
    assert result["persistence"] == 1.0 and result["C-mAP"] == 1.0 and result["metric"] == "frechet"
    lone = temporal_consistency(truth[:1], {k: poses[k] for k in list(poses)[:1]}, truth[:1])
    assert lone["num_pairs"] == 0 and lone["persistence"] is None and lone["C-mAP"] == lone["mAP"] == 1.0


def noisy_maps(seed, poses):
    """Per-frame noisy predictions of the road: shifted, with a dropped or an extra element."""
    rng = np.random.default_rng(seed)
    out = []
    for frame_id, p in poses.items():
        vector_map = seen(ROAD, p, frame_id, shift=rng.normal(0.0, 0.4, 2))
        elements = [MapElement(e.label, e.points, float(rng.uniform(0.3, 1.0))) for e in vector_map.elements
                    if rng.random() > 0.2]
        if rng.random() < 0.5:
            start = rng.uniform(-25, 25, 2)
            elements.append(MapElement("divider", [start, start + [10.0, 0.5]], 0.4))
        out.append(VectorMap(frame_id, elements))
    return out


angle = st.floats(-np.pi, np.pi, allow_nan=False)
shift = st.floats(-1e3, 1e3, allow_nan=False)


@pytest.mark.slow
@given(st.integers(0, 10_000), angle, shift, shift)
def test_a_rigid_motion_of_the_world_changes_nothing(seed, yaw, dx, dy):
    """Moving every pose by one rigid motion (the world moved, the maps in their ego frames the same)."""
    poses = drive(4, turn=0.03)
    truth, preds = maps_of(ROAD, poses), noisy_maps(seed, poses)
    moved = {k: pose(dx, dy, yaw) @ p for k, p in poses.items()}
    before, after = temporal_consistency(preds, poses, truth), temporal_consistency(preds, moved, truth)
    for key in ("persistence", "mAP", "C-mAP"):
        assert after[key] == pytest.approx(before[key], abs=1e-9), key
    assert (after["displacement"] is None) == (before["displacement"] is None)
    if before["displacement"] is not None:
        assert after["displacement"] == pytest.approx(before["displacement"], abs=1e-6)


@pytest.mark.slow
@given(st.integers(0, 10_000))
def test_c_ap_never_exceeds_ap_and_ap_is_map_aps(seed):
    poses = {**drive(4, turn=0.03), **drive(3, "scene-0001")}
    truth, preds = maps_of(ROAD, poses), noisy_maps(seed, poses)
    result = temporal_consistency(preds, poses, truth)
    reference = map_ap(preds, truth)
    assert result["mAP"] == pytest.approx(reference["mAP"])
    assert result["C-mAP"] <= result["mAP"] + 1e-12
    assert 0.0 <= result["persistence"] <= 1.0
    for label, entry in result["per_class"].items():
        for threshold, value in entry["by_threshold"].items():
            assert value["AP"] == pytest.approx(reference["per_class"][label][threshold])
            assert value["C-AP"] <= value["AP"] + 1e-12
    # Neither the order of the frames given nor their scene names change anything.
    shuffled = list(np.random.default_rng(seed).permutation(len(preds)))
    again = temporal_consistency([preds[i] for i in shuffled], poses, [truth[i] for i in shuffled])
    assert again["persistence"] == result["persistence"]
    assert again["C-mAP"] == pytest.approx(result["C-mAP"]) and again["mAP"] == pytest.approx(result["mAP"])


@given(st.lists(st.floats(-0.45, 0.45, allow_nan=False), min_size=2, max_size=6))
def test_displacement_is_the_mean_change_of_a_sideways_offset(offsets):
    """Lines parallel to the motion, frame k shifted sideways by o_k: displacement = mean |o_{k+1} - o_k|
    (every change is within 0.9 m, below the threshold, so every line persists)."""
    poses = drive(len(offsets))
    preds = maps_of(LINES, poses, shift=lambda k: (0.0, offsets[k]))
    result = temporal_consistency(preds, poses)
    assert result["persistence"] == 1.0
    assert result["displacement"] == pytest.approx(np.mean(np.abs(np.diff(offsets))), abs=1e-6)
