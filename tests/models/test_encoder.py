"""Encoder pieces not pinned down by the golden fixture: stochastic depth, MXCA switch."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.models.encoder import LGFI, STAGE_DILATIONS, drop_path, stage_drop_path_rates


class _Branch(nn.Module):
    rate: float

    @nn.compact
    def __call__(self, x, train):
        return drop_path(self, x, self.rate, train)


def test_drop_path_drops_whole_samples_and_rescales():
    x = jnp.ones((2000, 2, 2, 3))
    y = np.asarray(_Branch(0.25).apply({}, x, True, rngs={"dropout": jax.random.key(0)}))
    per_sample = y.reshape(2000, -1)
    assert np.all((per_sample == 0).all(1) | np.isclose(per_sample, 1 / 0.75).all(1))
    assert abs((per_sample[:, 0] == 0).mean() - 0.25) < 0.04
    np.testing.assert_array_equal(_Branch(0.25).apply({}, x, False), x)  # eval: identity


def test_drop_path_rates_rise_linearly_over_all_blocks():
    rates = stage_drop_path_rates(0.2)
    assert [len(r) for r in rates] == [len(d) + 1 for d in STAGE_DILATIONS]
    flat = [r for stage in rates for r in stage]
    assert flat[0] == 0.0 and flat[-1] == pytest.approx(0.2)
    assert np.all(np.diff(flat) > 0)


def test_mxca_off_attends_over_the_2d_channels_only():
    """attend_channels=64: XCA mixes channels 0..63 only; 64..95 get no attention update."""
    x = jax.random.normal(jax.random.key(1), (1, 4, 4, 96))
    module = LGFI(attend_channels=64)
    params = module.init(jax.random.key(2), x)
    assert params["params"]["xca"]["qkv"]["kernel"].shape == (64, 192)
    _, state = module.apply(params, x, capture_intermediates=True)
    assert state["intermediates"]["xca"]["__call__"][0].shape == (1, 16, 64)
    full = LGFI().init(jax.random.key(2), x)
    assert full["params"]["xca"]["qkv"]["kernel"].shape == (96, 288)
