"""The reference's 11 depth metrics and REL by depth range.

Each metric is computed per sample over pixels with gt > VALID_EPS and then averaged over samples
(`MetricAccumulator`). Depths in metres inside; RMSE and MAE are reported in millimetres like the
paper, iRMSE / iMAE in 1/km (the KITTI convention), REL and the deltas are unitless.
iRMSE / iMAE follow the reference: 1/(pred + 1e-8), with the inverse of a prediction <= 1e-4 m
taken as 0 (otherwise one zero pixel would dominate the whole table).
The functions are jnp code and accept numpy arrays, so the model and the classical baselines are
scored by exactly the same code.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.training.losses import VALID_EPS

METRIC_NAMES = ("rmse", "mae", "irmse", "imae", "rel", "d1", "d2", "d3", "d102", "d105", "d110")
# How each metric is shown: (column title, factor from the internal metres-based value).
DISPLAY = {
    "rmse": ("RMSE [mm]", 1000.0), "mae": ("MAE [mm]", 1000.0),
    "irmse": ("iRMSE [1/km]", 1000.0), "imae": ("iMAE [1/km]", 1000.0), "rel": ("REL", 1.0),
    "d1": ("D1", 1.0), "d2": ("D2", 1.0), "d3": ("D3", 1.0),
    "d102": ("D1.02", 1.0), "d105": ("D1.05", 1.0), "d110": ("D1.10", 1.0),
}
LOWER_IS_BETTER = {"rmse", "mae", "irmse", "imae", "rel"}
_EPS = 1e-8


def per_sample_metrics(pred, gt, max_depth: float) -> dict[str, jax.Array]:
    """pred, gt: (B,H,W,1) metres -> {name: (B,)} in metres / 1/m / ratios, plus "valid" (B,) pixel counts.

    pred is clamped to [0, max_depth] (the model's output range). A sample without valid GT
    gets zeros and valid == 0; the accumulator leaves it out.
    """
    pred = jnp.clip(jnp.asarray(pred, jnp.float32), 0.0, max_depth)
    gt = jnp.asarray(gt, jnp.float32)
    mask = gt > VALID_EPS
    axes = tuple(range(1, pred.ndim))
    count = jnp.sum(mask, axis=axes).astype(jnp.float32)
    denom = jnp.maximum(count, 1.0)

    def mean(x):
        return jnp.sum(jnp.where(mask, x, 0.0), axis=axes) / denom

    g = jnp.where(mask, gt, 1.0)  # keeps divisions finite off the mask
    diff = pred - gt
    # As the reference: the inverse of a non-positive prediction counts as 0, not 1e8 per metre.
    inv_pred = jnp.where(pred > VALID_EPS, 1.0 / (pred + _EPS), 0.0)
    inv_diff = inv_pred - 1.0 / (g + _EPS)
    ratio = jnp.maximum(pred / g, g / (pred + _EPS))
    out = {
        "rmse": jnp.sqrt(mean(diff * diff)),
        "mae": mean(jnp.abs(diff)),
        "irmse": jnp.sqrt(mean(inv_diff * inv_diff)),
        "imae": mean(jnp.abs(inv_diff)),
        "rel": mean(jnp.abs(diff) / g),
    }
    for name, thr in (("d1", 1.25), ("d2", 1.25**2), ("d3", 1.25**3),
                      ("d102", 1.02), ("d105", 1.05), ("d110", 1.10)):
        out[name] = mean((ratio < thr).astype(jnp.float32))
    out["valid"] = count
    return out


def rel_by_range(pred, gt, max_depth: float, bin_width: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Sum of |pred-gt|/gt and pixel count per GT depth bin [k*bin_width, (k+1)*bin_width).

    pred, gt: (B,H,W,1) metres -> (sums (nbins,), counts (nbins,)), nbins = ceil(max_depth/bin_width);
    gt at exactly max_depth falls in the last bin. Sums, not means, so batches can be added up.
    """
    nbins = int(np.ceil(max_depth / bin_width))
    pred = jnp.clip(jnp.asarray(pred, jnp.float32), 0.0, max_depth).reshape(-1)
    gt = jnp.asarray(gt, jnp.float32).reshape(-1)
    mask = gt > VALID_EPS
    rel = jnp.where(mask, jnp.abs(pred - gt) / jnp.where(mask, gt, 1.0), 0.0)
    idx = jnp.clip(jnp.floor(gt / bin_width).astype(jnp.int32), 0, nbins - 1)
    sums = jnp.zeros((nbins,), jnp.float32).at[idx].add(rel)
    counts = jnp.zeros((nbins,), jnp.float32).at[idx].add(mask.astype(jnp.float32))
    return sums, counts


class MetricAccumulator:
    """Adds up per-sample metrics and REL-by-range sums over an evaluation run (host side, float64)."""

    def __init__(self, max_depth: float, bin_width: float = 1.0):
        self.max_depth = float(max_depth)
        self.bin_width = float(bin_width)
        self.nbins = int(np.ceil(max_depth / bin_width))
        self.sums = {name: 0.0 for name in METRIC_NAMES}
        self.num_samples = 0
        self.range_sums = np.zeros(self.nbins)
        self.range_counts = np.zeros(self.nbins)

    def add(self, per_sample: dict, range_sums=None, range_counts=None, sample_mask=None) -> None:
        """per_sample: output of `per_sample_metrics`; sample_mask (B,) bool drops padding samples."""
        valid = np.asarray(per_sample["valid"]) > 0
        if sample_mask is not None:
            valid &= np.asarray(sample_mask, bool)
        for name in METRIC_NAMES:
            self.sums[name] += float(np.sum(np.asarray(per_sample[name], np.float64)[valid]))
        self.num_samples += int(valid.sum())
        if range_sums is not None:
            self.range_sums += np.asarray(range_sums, np.float64)
            self.range_counts += np.asarray(range_counts, np.float64)

    def merge_across_processes(self) -> None:
        """Replace this process's sums by the sums over every process (each scored its own
        samples); a no-op in one process. Every process must call it."""
        from tofjax.parallel import sum_over_processes

        flat = np.concatenate([[self.sums[n] for n in METRIC_NAMES], [self.num_samples],
                               self.range_sums, self.range_counts])
        total = sum_over_processes(flat)
        k = len(METRIC_NAMES)
        self.sums = {n: float(v) for n, v in zip(METRIC_NAMES, total[:k])}
        self.num_samples = int(round(total[k]))
        self.range_sums, self.range_counts = total[k + 1:k + 1 + self.nbins], total[k + 1 + self.nbins:]

    def result(self) -> dict:
        """{"metrics": {name: value in internal units}, "num_samples", "rel_by_range": [...]}."""
        if self.num_samples == 0:  # nothing scored: NaN, never a perfect 0 that wins "best"
            nan = float("nan")
            return {"metrics": {name: nan for name in METRIC_NAMES}, "num_samples": 0,
                    "rel_by_range": [{"lo_m": k * self.bin_width, "hi_m": (k + 1) * self.bin_width,
                                      "rel": None, "pixels": 0} for k in range(self.nbins)]}
        n = self.num_samples
        rel_range = [
            {"lo_m": k * self.bin_width, "hi_m": (k + 1) * self.bin_width,
             "rel": float(self.range_sums[k] / self.range_counts[k]) if self.range_counts[k] else None,
             "pixels": int(self.range_counts[k])}
            for k in range(self.nbins)
        ]
        return {"metrics": {name: self.sums[name] / n for name in METRIC_NAMES},
                "num_samples": self.num_samples, "rel_by_range": rel_range}


def display_metrics(metrics: dict) -> dict[str, float]:
    """Internal units -> the units of the tables ({column title: value})."""
    return {DISPLAY[k][0]: float(v) * DISPLAY[k][1] for k, v in metrics.items() if k in DISPLAY}
