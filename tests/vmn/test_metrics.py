import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from eval.metrics import map_ap
from vmn.geometry import resample_polyline
from vmn.metrics import chamfer_distance, frechet_distance, polyline_distances
from vmn.metrics_reference import frechet_loop, map_ap_reference
from vmn.types import MapElement, VectorMap

LINE = np.array([[0.0, 0.0], [10.0, 0.0]])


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
