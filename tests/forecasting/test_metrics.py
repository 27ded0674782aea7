import numpy as np
import pytest

from eval.metrics import forecast_errors, forecast_metrics


def random_forecasts(seed, num=200, modes=6, steps=30):
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(0, 1, size=(num, steps, 2)), axis=1)
    trajs = gt[:, None] + rng.normal(0, 1.5, size=(num, modes, steps, 2)).cumsum(axis=2) * 0.3
    logits = rng.normal(size=(num, modes))
    probs = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    return trajs, probs, gt


def test_golden_values_by_hand():
    gt = np.array([[[1.0, 0.0], [2.0, 0.0]]])
    trajs = np.array([[[[1.0, 0.0], [2.0, 3.0]],      # ADE 1.5, FDE 3
                       [[1.0, 1.0], [2.0, 1.0]]]])    # ADE 1.0, FDE 1
    probs = np.array([[0.75, 0.25]])
    result = forecast_metrics(trajs, probs, gt)
    assert result["minADE"] == pytest.approx(1.0)
    assert result["minFDE"] == pytest.approx(1.0)
    assert result["MR"] == 0.0
    assert result["MR_nuscenes"] == 0.0  # mode 2 stays within 2 m everywhere
    assert result["brier_minFDE"] == pytest.approx(1.0 + 0.75 ** 2)
    far = forecast_metrics(trajs + [0.0, 2.5], probs, gt)
    assert far["MR"] == 1.0 and far["MR_nuscenes"] == 1.0


def test_agrees_with_av2():
    metrics = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    trajs, probs, gt = random_forecasts(0)
    errors = forecast_errors(trajs, probs, gt)
    for i in range(len(gt)):
        ade = metrics.compute_ade(trajs[i], gt[i])
        fde = metrics.compute_fde(trajs[i], gt[i])
        best = int(np.argmin(fde))
        assert errors["minADE"][i] == pytest.approx(ade.min())
        assert errors["minFDE"][i] == pytest.approx(fde.min())
        assert errors["MR"][i] == float(metrics.compute_is_missed_prediction(trajs[i], gt[i], 2.0).all())
        assert errors["brier_minFDE"][i] == pytest.approx(metrics.compute_brier_fde(trajs[i], gt[i], probs[i])[best])
    assert 0.0 < errors["MR"].mean() < 1.0  # the arrays exercise both outcomes


def test_agrees_with_nuscenes_devkit():
    metrics = pytest.importorskip("nuscenes.eval.prediction.metrics")
    trajs, probs, gt = random_forecasts(1)
    errors = forecast_errors(trajs, probs, gt)
    modes = trajs.shape[1]
    for i in range(len(gt)):
        stacked = metrics.stack_ground_truth(gt[i], modes)
        p = probs[i][None]
        assert errors["minADE"][i] == pytest.approx(metrics.min_ade_k(trajs[i], stacked, p)[0, modes - 1])
        assert errors["minFDE"][i] == pytest.approx(metrics.min_fde_k(trajs[i], stacked, p)[0, modes - 1])
        assert errors["MR_nuscenes"][i] == metrics.miss_rate_top_k(trajs[i], stacked, p, 2.0)[0, modes - 1]
    assert 0.0 < errors["MR_nuscenes"].mean() < 1.0


@pytest.mark.parametrize("change, fragment", [
    (lambda t, p, g: (t[..., :1], p, g), "trajs: expected shape"),
    (lambda t, p, g: (t, p, g[:, :-1]), "gt: expected shape"),
    (lambda t, p, g: (t, p * 2, g), "sum to 1"),
    (lambda t, p, g: (np.where(t > 1, np.nan, t), p, g), "trajs: non-finite"),
    (lambda t, p, g: (t[:0], p[:0], g[:0]), "at least one sample"),
])
def test_bad_input_is_refused(change, fragment):
    trajs, probs, gt = random_forecasts(2, num=3)
    with pytest.raises(ValueError, match=fragment):
        forecast_metrics(*change(trajs, probs, gt))
