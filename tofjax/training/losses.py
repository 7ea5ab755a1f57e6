"""The reference training loss: L1 + L2 over valid ground truth, at three scales.

All depths are metres. A pixel counts when its ground truth is above `VALID_EPS`; pred and gt are
clamped to [0, max_depth] first, so far-away or negative predictions cannot dominate the loss.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

VALID_EPS = 1e-4  # the reference's t_valid: gt at or below this is "no measurement"


def _per_sample_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over `mask` per sample. (B,H,W,1) x2 -> (B,). 0 for a sample with no mask."""
    axes = tuple(range(1, values.ndim))
    num = jnp.sum(jnp.where(mask, values, 0.0), axis=axes)
    den = jnp.sum(mask, axis=axes).astype(values.dtype)
    # A sample without valid GT contributes 0 rather than NaN (the reference would divide by 0).
    return num / jnp.maximum(den, 1.0)


def l1_l2(pred: jax.Array, gt: jax.Array, max_depth: float, l1_weight: float = 1.0,
          l2_weight: float = 1.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Reference L1 + L2 at one scale.

    pred, gt: (B,H,W,1) metres. Each term is the per-sample mean over gt > VALID_EPS, summed over
    the batch and divided by B (i.e. the batch mean of per-sample means).
    Returns (scalar loss, {"l1", "l2"} scalars).
    """
    mask = gt > VALID_EPS
    p = jnp.clip(pred, 0.0, max_depth)
    g = jnp.clip(gt, 0.0, max_depth)
    diff = p - g
    batch = pred.shape[0]
    l1 = jnp.sum(_per_sample_mean(jnp.abs(diff), mask)) / batch
    l2 = jnp.sum(_per_sample_mean(diff * diff, mask)) / batch
    return l1_weight * l1 + l2_weight * l2, {"l1": l1, "l2": l2}


def max_pool_2x2(gt: jax.Array) -> jax.Array:
    """2x2 max pool of a (B,H,W,1) depth map -> (B,H/2,W/2,1): how the reference derives gt_2, gt_4."""
    b, h, w, c = gt.shape
    return gt[:, : h // 2 * 2, : w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def multiscale_loss(out: dict, gt: jax.Array, scale_weights: jax.Array, max_depth: float,
                    l1_weight: float = 1.0, l2_weight: float = 1.0
                    ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """w1*loss(pred, gt) + w2*loss(pred_2, gt_2) + w4*loss(pred_4, gt_4).

    out: model output with "pred" (B,H,W,1), "pred_2" (B,H/2,W/2,1), "pred_4" (B,H/4,W/4,1).
    scale_weights: (3,) array (w1, w2, w4); passed as an array so that the epoch schedule does
    not trigger a recompile. Returns (loss, aux) with aux the per-scale L1/L2 of each term.
    """
    gt_2 = max_pool_2x2(gt)
    gt_4 = max_pool_2x2(gt_2)
    total = jnp.zeros((), jnp.float32)
    aux = {}
    for i, (key, target) in enumerate((("pred", gt), ("pred_2", gt_2), ("pred_4", gt_4))):
        loss, parts = l1_l2(out[key], target, max_depth, l1_weight, l2_weight)
        total = total + scale_weights[i] * loss
        aux[f"l1_{key}"] = parts["l1"]
        aux[f"l2_{key}"] = parts["l2"]
    aux["loss"] = total
    return total, aux


def scale_weights_for_epoch(epoch: int, schedule: Sequence[Sequence[float]]) -> tuple[float, ...]:
    """Multi-scale weights for a 0-based `epoch`.

    schedule: rows (first_epoch, w1, w2, w4) with first_epoch 0-based and increasing, e.g.
    ((0, .8, .16, .04), (60, .9, .08, .02), (75, 1, 0, 0)): the paper's epochs 1-60, 61-75, 76+.
    """
    chosen = tuple(schedule[0][1:])
    for row in schedule:
        if epoch >= row[0]:
            chosen = tuple(row[1:])
    return tuple(float(w) for w in chosen)
