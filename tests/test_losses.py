"""Loss values against hand computation."""

import jax.numpy as jnp
import numpy as np

from tofjax.training import losses


def test_l1_l2_per_sample_mean_over_valid_gt():
    # sample 0: valid pixels gt (1, 2) pred (2, 2) -> l1 0.5, l2 0.5; pixel with gt 0 ignored.
    # sample 1: valid gt 50 (clamped to 40), pred 39 -> l1 1, l2 1.
    pred = np.zeros((2, 1, 3, 1), np.float32)
    gt = np.zeros((2, 1, 3, 1), np.float32)
    pred[0, 0, :, 0] = [2.0, 2.0, 7.0]
    gt[0, 0, :, 0] = [1.0, 2.0, 0.0]
    pred[1, 0, 0, 0], gt[1, 0, 0, 0] = 39.0, 50.0
    loss, parts = losses.l1_l2(jnp.asarray(pred), jnp.asarray(gt), max_depth=40.0)
    np.testing.assert_allclose(parts["l1"], (0.5 + 1.0) / 2, rtol=1e-6)
    np.testing.assert_allclose(parts["l2"], (0.5 + 1.0) / 2, rtol=1e-6)
    np.testing.assert_allclose(loss, 1.5, rtol=1e-6)


def test_sample_without_gt_contributes_zero():
    pred = jnp.ones((2, 2, 2, 1))
    gt = jnp.zeros((2, 2, 2, 1)).at[0].set(2.0)
    _, parts = losses.l1_l2(pred, gt, 40.0)
    np.testing.assert_allclose(parts["l1"], 0.5)  # (1 + 0) / 2


def test_max_pool_and_multiscale_weights():
    gt = jnp.arange(16.0).reshape(1, 4, 4, 1)
    np.testing.assert_array_equal(losses.max_pool_2x2(gt)[0, :, :, 0], [[5, 7], [13, 15]])
    out = {"pred": gt + 1.0, "pred_2": losses.max_pool_2x2(gt) + 2.0,
           "pred_4": losses.max_pool_2x2(losses.max_pool_2x2(gt)) + 3.0}
    # gt 0 at pixel (0,0) is invalid at full scale; the pooled maps are all valid.
    total, aux = losses.multiscale_loss(out, gt, jnp.array([0.8, 0.16, 0.04]), 40.0)
    np.testing.assert_allclose(aux["l1_pred"], 1.0)
    np.testing.assert_allclose(aux["l2_pred_2"], 4.0)
    np.testing.assert_allclose(total, 0.8 * 2 + 0.16 * 6 + 0.04 * 12, rtol=1e-6)


def test_scale_weight_schedule():
    sched = ((0, 0.8, 0.16, 0.04), (60, 0.9, 0.08, 0.02), (75, 1.0, 0.0, 0.0))
    assert losses.scale_weights_for_epoch(0, sched) == (0.8, 0.16, 0.04)
    assert losses.scale_weights_for_epoch(59, sched) == (0.8, 0.16, 0.04)
    assert losses.scale_weights_for_epoch(60, sched) == (0.9, 0.08, 0.02)
    assert losses.scale_weights_for_epoch(75, sched) == (1.0, 0.0, 0.0)
