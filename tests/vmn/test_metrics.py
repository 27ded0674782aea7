import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from eval.metrics import map_ap
from vmn import nearest_gt
from vmn.geometry import resample_polyline, resample_polylines
from vmn.io import iter_map_arrays, write_maps
from vmn.metrics import MapAP
from vmn.metrics_reference import frechet_loop, map_ap_reference
from vmn.nearest_gt import nearest_ground_truth
from vmn.polyline_distance import chamfer_distance, frechet_distance, polyline_distances
from vmn.types import MapElement, VectorMap

LINE = np.array([[0.0, 0.0], [10.0, 0.0]])
SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])


def divider(points, score=1.0):
    return MapElement("divider", np.asarray(points, dtype=float), score=score)


def ap(preds, gts, metric="chamfer"):
    return map_ap(preds, gts, metric)["per_class"]["divider"]


def test_perfect_predictions_score_one():
    gts = [VectorMap("s/0", [divider(LINE), divider(LINE + [0, 4])])]
    preds = [VectorMap("s/0", [divider(LINE, 0.9), divider(LINE + [0, 4], 0.8)])]
    for metric in ("chamfer", "frechet"):
        result = map_ap(preds, gts, metric)
        assert result["per_class"]["divider"]["AP"] == 1.0
        assert result["mAP"] == 1.0  # classes without ground truth are left out
        assert result["per_class"]["boundary"]["AP"] is None


def test_all_false_positives_score_zero():
    gts = [VectorMap("s/0", [divider(LINE)])]
    preds = [VectorMap("s/0", [divider(LINE + [0, 5], 0.9), divider(LINE + [30, 0], 0.5)])]
    assert ap(preds, gts)["AP"] == 0.0


def test_one_missed_element_halves_ap():
    gts = [VectorMap("s/0", [divider(LINE), divider(LINE + [0, 4])])]
    preds = [VectorMap("s/0", [divider(LINE, 0.9)])]
    assert ap(preds, gts)["AP"] == pytest.approx(0.5)


def test_duplicate_detections():
    # Ranked TP, FP (duplicate of the same element), TP: recall 0.5 at precision 1,
    # recall 1 at precision 2/3 -> AP = 0.5 * 1 + 0.5 * 2/3.
    gts = [VectorMap("s/0", [divider(LINE), divider(LINE + [0, 4])])]
    preds = [VectorMap("s/0", [divider(LINE, 0.9), divider(LINE + [0.05, 0], 0.8), divider(LINE + [0, 4], 0.7)])]
    assert ap(preds, gts)["AP"] == pytest.approx(0.5 + 0.5 * 2 / 3)
    # A lower-scored duplicate after all hits costs nothing under the precision envelope.
    preds = [VectorMap("s/0", [divider(LINE, 0.9), divider(LINE + [0, 4], 0.8), divider(LINE, 0.1)])]
    assert ap(preds, gts)["AP"] == pytest.approx(1.0)


def test_prediction_in_a_frame_without_ground_truth_of_its_class_is_a_false_positive():
    gts = [VectorMap("s/0", [divider(LINE)]), VectorMap("s/1", [MapElement("boundary", LINE)])]
    preds = [VectorMap("s/0", [divider(LINE, 0.9)]), VectorMap("s/1", [divider(LINE, 0.95)])]
    # Ranked FP then TP: recall 1 reached at precision 1/2.
    assert ap(preds, gts)["AP"] == pytest.approx(0.5)


def test_thresholds_on_a_lateral_shift():
    gts = [VectorMap("s/0", [divider(LINE)])]
    preds = [VectorMap("s/0", [divider(LINE + [0, 0.7])])]
    for metric in ("chamfer", "frechet"):
        result = ap(preds, gts, metric)
        assert (result["0.5"], result["1.0"], result["1.5"]) == (0.0, 1.0, 1.0)
        assert result["AP"] == pytest.approx(2 / 3)


def test_each_prediction_is_judged_against_its_nearest_ground_truth_only():
    # The second prediction's nearest ground truth is already taken, so it is a
    # false positive even though another ground truth lies within the threshold.
    gts = [VectorMap("s/0", [divider(LINE), divider(LINE + [0, 1.4])])]
    preds = [VectorMap("s/0", [divider(LINE, 0.9), divider(LINE + [0, 0.3], 0.8)])]
    result = ap(preds, gts)
    assert result["1.5"] == pytest.approx(0.5)


def test_bad_input_is_refused():
    gts = [VectorMap("s/0", [divider(LINE)])]
    with pytest.raises(ValueError, match="frame ids do not match.*'s/0'"):
        map_ap([VectorMap("s/9", [])], gts)
    with pytest.raises(ValueError, match="unknown metric"):
        map_ap(gts, gts, "hausdorff")
    with pytest.raises(ValueError, match="thresholds"):
        map_ap(gts, gts, thresholds=(-1.0,))
    with pytest.raises(ValueError, match="no frames"):
        map_ap([], [])


def random_maps(rng, num_frames, classes=("divider", "boundary", "ped_crossing")):
    gts, preds = [], []
    for f in range(num_frames):
        gt_elements, pred_elements = [], []
        for label in classes:
            for _ in range(rng.integers(0, 4)):
                start = rng.uniform([-25, -12], [15, 12])
                points = start + np.cumsum(rng.uniform([1, -1], [5, 1], size=(rng.integers(2, 5), 2)), axis=0)
                gt_elements.append(MapElement(label, points))
                if rng.random() < 0.8:
                    noisy = points + rng.normal(0, rng.choice([0.1, 0.5, 1.0]), size=points.shape)
                    pred_elements.append(MapElement(label, noisy, score=rng.random()))
            for _ in range(rng.integers(0, 2)):
                start = rng.uniform([-25, -12], [15, 12])
                pred_elements.append(MapElement(label, np.stack([start, start + [4, 1]]), score=rng.random()))
        gts.append(VectorMap(f"s/{f}", gt_elements))
        preds.append(VectorMap(f"s/{f}", pred_elements))
    return preds, gts


@pytest.mark.parametrize("metric", ["chamfer", "frechet"])
def test_map_ap_equals_the_per_pair_reference(metric):
    preds, gts = random_maps(np.random.default_rng(3), 4)
    fast = map_ap(preds, gts, metric)
    slow = map_ap_reference(preds, gts, metric)
    for label, entry in slow["per_class"].items():
        for key, value in entry.items():
            assert fast["per_class"][label][key] == pytest.approx(value), (label, key)
    assert fast["mAP"] == pytest.approx(slow["mAP"])
    assert 0.0 < fast["mAP"] < 1.0


coordinate = st.floats(-40, 40, allow_nan=False, allow_infinity=False)
polyline = st.integers(2, 6).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coordinate))


def resampled(points):
    return resample_polyline(points, 40)


@given(polyline, polyline)
def test_chamfer_is_symmetric_and_zero_on_identical(a, b):
    a, b = resampled(a), resampled(b)
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a))
    assert chamfer_distance(a, a) == 0.0


@given(polyline, polyline)
def test_frechet_bounds_hausdorff_and_ignores_prediction_direction(a, b):
    a, b = resampled(a), resampled(b)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    hausdorff = max(d.min(axis=1).max(), d.min(axis=0).max())
    both_ways = polyline_distances(a[None], b[None], "frechet")[0]
    assert frechet_distance(a, b) >= hausdorff - 1e-9
    assert both_ways >= hausdorff - 1e-9
    assert both_ways == pytest.approx(polyline_distances(a[::-1][None], b[None], "frechet")[0])
    assert frechet_distance(a, b) == pytest.approx(frechet_loop(a, b))


@given(polyline, polyline, arrays(np.float64, 2, elements=st.floats(-100, 100)))
def test_distances_are_translation_invariant(a, b, shift):
    a, b = resampled(a), resampled(b)
    for metric in ("chamfer", "frechet"):
        moved = polyline_distances((a + shift)[None], (b + shift)[None], metric)[0]
        assert moved == pytest.approx(polyline_distances(a[None], b[None], metric)[0], abs=1e-6)


def crossing(points, score=1.0):
    return MapElement("ped_crossing", np.asarray(points, dtype=float), score=score)


def restarted(ring, vertex):
    """The same closed polyline started at another of its vertices."""
    body = np.roll(ring[:-1], -vertex, axis=0)
    return np.vstack([body, body[:1]])


def test_where_a_crossing_starts_and_which_way_it_runs_do_not_change_its_frechet_ap():
    """The same crossing started one corner along used to score Chamfer 100, Fréchet 0."""
    gts = [VectorMap("s/0", [crossing(SQUARE)])]
    for ring in (restarted(SQUARE, 1), restarted(SQUARE, 3)[::-1]):
        result = map_ap([VectorMap("s/0", [crossing(ring)])], gts, "frechet")
        assert result["per_class"]["ped_crossing"]["AP"] == 1.0
    # 0.7 m off sideways: a bottom-edge midpoint is 0.7 m from the nearest point of the other
    # ring, so the Fréchet distance is 0.7 m from any start, as it is from the same start.
    shifted = restarted(SQUARE + [0.0, 0.7], 2)[::-1]
    entry = map_ap([VectorMap("s/0", [crossing(shifted)])], gts, "frechet")["per_class"]["ped_crossing"]
    assert (entry["0.5"], entry["1.0"], entry["1.5"]) == (0.0, 1.0, 1.0)


def test_a_resampled_ring_rotated_by_a_third_is_at_frechet_distance_zero():
    ring = resample_polyline(SQUARE, 100)
    rotated = np.vstack([ring[33:-1], ring[:34]])
    assert np.array_equal(rotated[0], rotated[-1])
    assert polyline_distances(rotated[None], ring[None], "frechet")[0] == 0.0
    assert polyline_distances(rotated[::-1][None], ring[None], "frechet")[0] == 0.0
    # Rings are compared cyclically, open polylines are not: the square cut open at a corner.
    assert polyline_distances(resample_polyline(SQUARE[:-1], 100)[None], ring[None], "frechet")[0] > 1.0


def test_false_positives_of_a_class_without_ground_truth_are_reported_not_dropped():
    """80 invented crossings on a split without crossings left mAP at 100 with no word."""
    gts = [VectorMap(f"s/{f}", [divider(LINE)]) for f in range(4)]
    invented = [crossing(SQUARE + [f, 0], score=0.99) for f in range(20)]
    preds = [VectorMap(f"s/{f}", [divider(LINE, 0.9), *invented]) for f in range(4)]
    for metric in ("chamfer", "frechet"):
        result = map_ap(preds, gts, metric)
        assert result["mAP"] == 1.0                                   # the mean stays over evaluated classes
        assert result["per_class"]["ped_crossing"]["AP"] is None
        assert result["unscored_classes"] == {"ped_crossing": {"false_positives": 80}}
        assert len(result["warnings"]) == 1
        assert "ped_crossing" in result["warnings"][0] and "80 false positives" in result["warnings"][0]
    clean = map_ap([VectorMap(f"s/{f}", [divider(LINE)]) for f in range(4)], gts)
    assert clean["unscored_classes"] == {} and clean["warnings"] == []


@pytest.mark.slow
def test_rings_score_as_the_per_pair_reference_scores_them():
    rng = np.random.default_rng(5)
    big = np.array([[-6.0, -2.0], [6.0, -2.0], [6.0, 2.0], [-6.0, 2.0], [-6.0, -2.0]])
    noisy = restarted(big, 2) + rng.normal(0, 0.3, size=big.shape)
    noisy[-1] = noisy[0]
    gts = [VectorMap("s/0", [crossing(big)]), VectorMap("s/1", [divider(LINE)])]
    preds = [VectorMap("s/0", [crossing(noisy, 0.8), crossing(big[:-1] + [0.2, 0.1], 0.6)]),
             VectorMap("s/1", [divider(LINE, 0.9), MapElement("boundary", LINE, 0.5)])]
    for metric in ("chamfer", "frechet"):
        fast, slow = map_ap(preds, gts, metric), map_ap_reference(preds, gts, metric)
        for label, entry in slow["per_class"].items():
            for key, value in entry.items():
                assert fast["per_class"][label][key] == pytest.approx(value), (metric, label, key)
        assert fast["mAP"] == pytest.approx(slow["mAP"])
        assert fast["unscored_classes"] == slow["unscored_classes"] == {"boundary": {"false_positives": 1}}
    assert map_ap(preds, gts, "frechet")["per_class"]["ped_crossing"]["AP"] == 1.0


ring_vertices = st.integers(3, 6).flatmap(lambda n: arrays(np.float64, (n, 2), elements=st.floats(-20, 20)))


def resampled_ring(vertices):
    return resample_polyline(np.vstack([vertices, vertices[:1]]), 20)


def rotate(ring, k):
    """A resampled ring started k samples along (its first and last samples stay equal)."""
    body = np.roll(ring[:-1], -k, axis=0)
    return np.vstack([body, body[:1]])


def frechet_over_starts(a, b):
    """The definition, by brute force: every start of each ring, both directions of ``a``."""
    starts_a = [rotate(a, k) for k in range(len(a) - 1)] if np.array_equal(a[0], a[-1]) else [a]
    starts_b = [rotate(b, k) for k in range(len(b) - 1)] if np.array_equal(b[0], b[-1]) else [b]
    return min(frechet_distance(x[::step], y) for x in starts_a for y in starts_b for step in (1, -1))


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(ring_vertices, st.one_of(ring_vertices, polyline), st.integers(0, 18), st.booleans())
def test_a_rings_start_never_changes_its_frechet_distance(vertices, other, k, other_is_ring):
    ring = resampled_ring(vertices)
    other = resampled_ring(other) if other_is_ring else resampled(other)[::2]
    expected = frechet_over_starts(ring, other)
    for a in (ring, rotate(ring, k), rotate(ring, k)[::-1]):
        assert polyline_distances(a[None], other[None], "frechet")[0] == pytest.approx(expected, abs=1e-9)
        assert polyline_distances(other[None], a[None], "frechet")[0] == pytest.approx(expected, abs=1e-9)
    # Under a cutoff, a distance within it is exact and one beyond it stays beyond it.
    cut = polyline_distances(ring[None], other[None], "frechet", cutoff=2.0)[0]
    assert cut == pytest.approx(expected, abs=1e-9) if expected <= 2.0 else cut > 2.0


# --- Large files: the pruned nearest search, streaming in blocks, time and memory (issue 31, part 6) ---

def mixed_maps(rng, num_frames, ties=True):
    """Frames of open polylines and crossings (rings): noisy copies, rings restarted elsewhere,
    false positives; scores rounded so that many are equal (their order must not change)."""
    gts, preds = [], []
    for f in range(num_frames):
        gt_elements, pred_elements = [], []
        for _ in range(rng.integers(1, 5)):
            start = rng.uniform([-25, -12], [15, 12])
            points = start + np.cumsum(rng.uniform([1, -1], [5, 1], size=(rng.integers(2, 6), 2)), axis=0)
            label = str(rng.choice(["divider", "boundary"]))
            gt_elements.append(MapElement(label, points))
            for _ in range(rng.integers(0, 3)):
                noisy = points + rng.normal(0, rng.choice([0.1, 0.4, 0.9]), size=points.shape)
                pred_elements.append(MapElement(label, noisy[::rng.choice([1, -1])], score=rng.random()))
        for _ in range(rng.integers(0, 3)):
            ring = SQUARE * rng.uniform(0.5, 2.0) + rng.uniform([-25, -12], [20, 8])
            gt_elements.append(crossing(ring))
            noisy = restarted(ring, int(rng.integers(0, 4))) + rng.normal(0, rng.choice([0.1, 0.5]), size=ring.shape)
            noisy[-1] = noisy[0]
            pred_elements.append(crossing(noisy[::rng.choice([1, -1])], score=rng.random()))
        for _ in range(rng.integers(0, 4)):
            start = rng.uniform([-25, -12], [15, 12])
            label = str(rng.choice(["divider", "boundary", "ped_crossing"]))
            pred_elements.append(MapElement(label, np.stack([start, start + rng.uniform([1, -3], [9, 3])]),
                                            score=rng.random()))
        if ties:
            for element in pred_elements:
                element.score = round(element.score, 1)
        gts.append(VectorMap(f"s/{f:03d}", gt_elements))
        preds.append(VectorMap(f"s/{f:03d}", pred_elements))
    return preds, gts


def lines_of(maps, label):
    frames, lines = [], []
    for index, vector_map in enumerate(maps):
        for element in vector_map.of_class(label):
            frames.append(index)
            lines.append(element.points)
    return np.array(frames, dtype=np.int64), lines


def all_pairs_nearest(pred_frames, pred_lines, gt_frames, gt_lines, metric):
    """The nearest ground truth by computing every same-frame pair (ties to the lower index)."""
    pred_points, gt_points = resample_polylines(pred_lines, 100), resample_polylines(gt_lines, 100)
    nearest, distance = np.full(len(pred_lines), -1), np.full(len(pred_lines), np.inf)
    for i in range(len(pred_lines)):
        same = np.flatnonzero(gt_frames == pred_frames[i])
        if len(same):
            d = polyline_distances(np.repeat(pred_points[i:i + 1], len(same), axis=0), gt_points[same], metric)
            nearest[i], distance[i] = same[np.argmin(d)], d.min()
    return nearest, distance


@pytest.mark.slow
@pytest.mark.parametrize("metric", ["chamfer", "frechet"])
def test_the_pruned_nearest_search_finds_what_computing_every_pair_finds(metric):
    preds, gts = mixed_maps(np.random.default_rng(11), 30)
    for label in ("divider", "boundary", "ped_crossing"):
        pred_frames, pred_lines = lines_of(preds, label)
        gt_frames, gt_lines = lines_of(gts, label)
        expected, expected_distance = all_pairs_nearest(pred_frames, pred_lines, gt_frames, gt_lines, metric)
        for cutoff in (1.5, np.inf):
            nearest, distance = nearest_ground_truth(pred_frames, pred_lines, gt_frames, gt_lines, metric, cutoff)
            within = expected_distance <= cutoff
            assert within.any()
            np.testing.assert_array_equal(nearest[within], expected[within])
            np.testing.assert_array_equal(distance[within], expected_distance[within])   # the same, exactly
            assert np.all(nearest[~within] == -1) and np.all(np.isinf(distance[~within]))


def test_a_distance_equal_to_a_threshold_is_judged_as_its_exact_distance():
    """The lower bounds that prune pairs must not prune one lying exactly at the cutoff (1.5 m)."""
    gts = [VectorMap("s/0", [divider(LINE)])]
    for shift in (0.5, 1.0, 1.5):
        preds = [VectorMap("s/0", [divider(LINE + [0, shift])])]
        for metric in ("chamfer", "frechet"):
            exact = polyline_distances(resample_polylines([LINE + [0, shift]], 100),
                                       resample_polylines([LINE], 100), metric)[0]
            result = ap(preds, gts, metric)
            assert [result[t] for t in ("0.5", "1.0", "1.5")] == [float(exact <= t) for t in (0.5, 1.0, 1.5)]
    # Chamfer comes out exactly 1.5 (Fréchet one ulp above, through resampling and cdist).
    assert ap([VectorMap("s/0", [divider(LINE + [0, 1.5])])], gts)["1.5"] == 1.0


def test_predictions_whose_every_candidate_is_pruned_are_false_positives():
    """Boxes that overlap (a candidate) but a polyline far from the other (pruned by its bound)."""
    gts = [VectorMap("s/0", [divider(LINE), crossing(SQUARE)])]
    across = np.array([[5.0, -20.0], [5.0, 20.0]])
    preds = [VectorMap("s/0", [divider(across, 0.9), crossing(np.array([[1.0, -20], [3, -20], [3, 20], [1, 20],
                                                                         [1, -20]]), 0.8)])]
    for metric in ("chamfer", "frechet"):
        result = map_ap(preds, gts, metric)
        assert result["per_class"]["divider"]["AP"] == 0.0
        assert result["per_class"]["ped_crossing"]["AP"] == 0.0


@pytest.mark.slow
def test_streaming_in_blocks_in_any_frame_order_gives_map_ap_exactly():
    preds, gts = mixed_maps(np.random.default_rng(4), 40)
    expected = {metric: map_ap(preds, gts, metric) for metric in ("chamfer", "frechet")}
    shuffled = [preds[i] for i in np.random.default_rng(0).permutation(len(preds))]
    for block_elements in (1, 7, 10**6):
        with MapAP(gts, ("chamfer", "frechet"), block_elements=block_elements) as scorer:
            scorer.add_all(shuffled)
            assert scorer.results() == expected, block_elements


def test_the_r_tree_finds_the_candidates_that_testing_every_box_finds(monkeypatch):
    preds, gts = mixed_maps(np.random.default_rng(8), 12)
    expected = {metric: map_ap(preds, gts, metric) for metric in ("chamfer", "frechet")}
    monkeypatch.setattr(nearest_gt, "_TREE_MIN_GT", 0)   # every frame through the STRtree
    assert {metric: map_ap(preds, gts, metric) for metric in ("chamfer", "frechet")} == expected


def test_streaming_refuses_what_map_ap_refuses():
    preds, gts = mixed_maps(np.random.default_rng(1), 3)
    scorer = MapAP(gts)
    scorer.add(preds[0])
    with pytest.raises(ValueError, match="duplicate frame id 's/000'"):
        scorer.add(preds[0])
    scorer = MapAP(gts)
    scorer.add_all([preds[0], VectorMap("other/1", [])])
    with pytest.raises(ValueError) as streamed:
        scorer.results()
    with pytest.raises(ValueError) as listed:
        map_ap([preds[0], VectorMap("other/1", [])], gts)
    assert str(streamed.value) == str(listed.value)
    assert "2 ground-truth frames without prediction, 1 predicted frames" in str(streamed.value)


def road_maps(length, frames=2, seed=0):
    """Frames of a straight road ``length`` metres long: every 20 m two boundaries, a divider and a
    crossing, each with a noisy copy (and a false positive for the lines). Elements per metre stay the
    same, so a road 4 times as long has 4 times as many elements, and the same number within reach of each."""
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for f in range(frames):
        gt, pred = [], []
        for x0 in np.arange(0.0, length, 20.0):
            for label, y in (("boundary", -7.0), ("divider", 0.0), ("boundary", 7.0)):
                line = np.stack([x0 + np.linspace(0, 18, 6), y + rng.normal(0, 0.2, 6)], axis=1)
                gt.append(MapElement(label, line))
                pred.append(MapElement(label, line + rng.normal(0, 0.3, line.shape), score=rng.random()))
                pred.append(MapElement(label, line + rng.uniform(-3, 3, 2), score=rng.random()))
            ring = SQUARE * [1.0, 2.0] + [x0 + 2, -4]
            noisy = ring + rng.normal(0, 0.3, ring.shape)
            noisy[-1] = noisy[0]
            gt.append(crossing(ring))
            pred.append(crossing(noisy, score=rng.random()))
        gts.append(VectorMap(f"road/{f}", gt))
        preds.append(VectorMap(f"road/{f}", pred))
    return preds, gts


@pytest.mark.slow
def test_scoring_time_grows_as_the_number_of_elements(tmp_path):
    """A file of 4N elements (frames of a road 4 times as long: more than _TREE_MIN_GT ground truths
    of a class in a frame) scores in under 6 times the time of N; quadratic growth would take 16."""
    times = {}
    for scale in (1, 4):
        preds, gts = road_maps(1000 * scale)
        path = tmp_path / f"pred{scale}.jsonl"
        write_maps(path, preds)
        runs = []
        for _ in range(3):
            start = time.perf_counter()
            with MapAP(gts, ("chamfer", "frechet")) as scorer:
                scorer.add_all(iter_map_arrays(path))
                results = scorer.results()
            runs.append(time.perf_counter() - start)
        assert results["chamfer"]["mAP"] > 0.5
        times[scale] = min(runs)   # the least of three: the run least disturbed by other work
    assert times[4] < 6 * times[1], times


def repeated_frame_files(tmp_path, num_frames):
    """A frame of 99 predictions (20 points each) and 9 ground truths, ``num_frames`` times over."""
    rng = np.random.default_rng(0)
    gt, pred = [], []
    for label in ("divider", "boundary", "ped_crossing"):
        for _ in range(3):
            line = rng.uniform([-25, -12], [10, 12]) + np.cumsum(rng.uniform([1, -0.5], [3, 0.5], (6, 2)), axis=0)
            if label == "ped_crossing":
                line[-1] = line[0]
            gt.append(MapElement(label, line))
        for k in range(30):
            base = gt[-1 - k % 3].points
            points = np.linspace(base[0], base[-1], 20) + rng.normal(0, 0.5, (20, 2))
            if label == "ped_crossing":
                points[-1] = points[0]
            pred.append(MapElement(label, points, score=rng.random()))
    paths = tmp_path / f"pred{num_frames}.jsonl", tmp_path / f"gt{num_frames}.jsonl"
    write_maps(paths[0], [VectorMap(f"s/{f:05d}", pred) for f in range(num_frames)])
    write_maps(paths[1], [VectorMap(f"s/{f:05d}", gt) for f in range(num_frames)])
    return paths


@pytest.mark.slow
def test_streamed_scoring_memory_does_not_grow_with_the_file(tmp_path):
    """Peak traced memory of reading and scoring a file of 4N elements against one of N: the
    difference is what is kept per prediction (about 50 bytes), not the maps (reading the files
    whole and scoring them, as evaluate did, kept 4,500 bytes per added element)."""
    peaks = {}
    for frames in (15, 60):
        pred_path, gt_path = repeated_frame_files(tmp_path, frames)
        gts = list(iter_map_arrays(gt_path))
        tracemalloc.start()
        try:
            with MapAP(gts, ("chamfer", "frechet"), block_elements=200) as scorer:
                scorer.add_all(iter_map_arrays(pred_path))
                results = scorer.results()
            peaks[frames] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert results["chamfer"]["per_class"]["divider"]["num_pred"] == 30 * frames
    added_elements = 99 * (60 - 15)
    assert (peaks[60] - peaks[15]) / added_elements < 500, peaks


def test_progress_bars_on_request(tmp_path, capsys):
    preds, gts = mixed_maps(np.random.default_rng(2), 5)
    write_maps(tmp_path / "pred.jsonl", preds)
    with MapAP(gts, progress=True) as scorer:
        scorer.add_all(iter_map_arrays(tmp_path / "pred.jsonl", progress=True))
        scorer.results()
    err = capsys.readouterr().err
    assert "read maps" in err and "score:" in err and "/5 [" in err   # bytes read; frames scored of 5
    map_ap(preds, gts)   # none unless asked for
    assert capsys.readouterr().err == ""
