"""Metric functions against hand-computed values; baselines on toy maps."""

import numpy as np

from tofjax.evaluation import baselines, metrics


def _maps():
    # one sample, 4 pixels: gt (1, 2, 4, 0) pred (1.1, 1.5, 4, 9); the gt-0 pixel is ignored.
    gt = np.array([1.0, 2.0, 4.0, 0.0], np.float32).reshape(1, 1, 4, 1)
    pred = np.array([1.1, 1.5, 4.0, 9.0], np.float32).reshape(1, 1, 4, 1)
    return pred, gt


def test_metrics_hand_computed():
    pred, gt = _maps()
    m = {k: float(v[0]) for k, v in metrics.per_sample_metrics(pred, gt, 40.0).items()}
    d = np.array([0.1, -0.5, 0.0])
    np.testing.assert_allclose(m["rmse"], np.sqrt(np.mean(d**2)), rtol=1e-5)
    np.testing.assert_allclose(m["mae"], 0.2, rtol=1e-5)
    inv = np.array([1 / 1.1 - 1, 1 / 1.5 - 0.5, 0.0])
    np.testing.assert_allclose(m["irmse"], np.sqrt(np.mean(inv**2)), rtol=1e-4)
    np.testing.assert_allclose(m["imae"], np.mean(np.abs(inv)), rtol=1e-4)
    np.testing.assert_allclose(m["rel"], (0.1 + 0.25 + 0) / 3, rtol=1e-5)
    # ratios 1.1, 1.333, 1.0
    np.testing.assert_allclose(m["d1"], 2 / 3, rtol=1e-6)
    np.testing.assert_allclose(m["d2"], 1.0)
    np.testing.assert_allclose(m["d3"], 1.0)
    np.testing.assert_allclose(m["d102"], 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(m["d105"], 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(m["d110"], 1 / 3, rtol=1e-6)  # ratio 1.1 is not < 1.10
    assert m["valid"] == 3


def test_accumulator_averages_samples_and_ranges():
    pred, gt = _maps()
    acc = metrics.MetricAccumulator(max_depth=5.0)
    both_p, both_g = np.concatenate([pred, pred * 0 + 2.0]), np.concatenate([gt, gt])
    per = metrics.per_sample_metrics(both_p, both_g, 5.0)
    sums, counts = metrics.rel_by_range(both_p, both_g, 5.0)
    acc.add(per, sums, counts)
    res = acc.result()
    assert res["num_samples"] == 2
    mae2 = (1 + 0 + 2) / 3
    np.testing.assert_allclose(res["metrics"]["mae"], (0.2 + mae2) / 2, rtol=1e-5)
    bins = res["rel_by_range"]
    assert len(bins) == 5
    np.testing.assert_allclose(bins[1]["rel"], (0.1 + 1.0) / 2, rtol=1e-5)  # gt 1 m
    np.testing.assert_allclose(bins[4]["rel"], (0.0 + 0.5) / 2, rtol=1e-5)  # gt 4 m
    assert bins[0]["rel"] is None and bins[0]["pixels"] == 0
    shown = metrics.display_metrics(res["metrics"])
    np.testing.assert_allclose(shown["MAE [mm]"], 1000 * (0.2 + mae2) / 2, rtol=1e-5)


def test_baselines_fill_holes():
    sparse = np.zeros((1, 5, 5, 1), np.float32)
    sparse[0, 0, 0, 0], sparse[0, 4, 4, 0] = 1.0, 3.0
    near = baselines.run_baseline("nearest", sparse)[0, ..., 0]
    assert near[1, 0] == 1.0 and near[4, 3] == 3.0
    idw = baselines.run_baseline("idw", sparse)[0, ..., 0]
    np.testing.assert_allclose(idw[2, 2], 2.0, rtol=1e-5)  # equidistant -> mean
    assert idw[0, 0] == 1.0 and 1.0 < idw[0, 1] < 2.0


def test_inverse_metrics_ignore_zero_predictions_like_the_reference():
    gt = np.array([1.0, 2.0, 4.0, 5.0], np.float32).reshape(1, 1, 4, 1)
    pred = np.array([1.0, 2.0, 4.0, 0.0], np.float32).reshape(1, 1, 4, 1)
    m = {k: float(v[0]) for k, v in metrics.per_sample_metrics(pred, gt, 40.0).items()}
    np.testing.assert_allclose(m["irmse"], np.sqrt(0.2**2 / 4), rtol=1e-5)  # 1/pred taken as 0
    np.testing.assert_allclose(m["imae"], 0.2 / 4, rtol=1e-5)


def test_empty_evaluation_is_nan_not_perfect():
    acc = metrics.MetricAccumulator(max_depth=5.0)
    res = acc.result()
    assert res["num_samples"] == 0 and all(np.isnan(v) for v in res["metrics"].values())
