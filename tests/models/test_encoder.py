"""Encoder pieces not pinned down by the golden fixture: stochastic depth, stage-0 LGFI switch."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.models.encoder import STAGE_DILATIONS, Stage, drop_path, stage_drop_path_rates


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


def test_stage_without_lgfi_is_its_sdc_blocks_only():
    """use_lgfi=False (no stage-0 MXCA): the LGFI block is absent, not bypassed."""
    x = jax.random.normal(jax.random.key(1), (1, 4, 4, 64))
    without = Stage((1, 2, 3), use_pos_emb=True, use_lgfi=False)
    variables = without.init(jax.random.key(2), x)
    assert sorted(variables["params"]) == ["0", "1", "2"]
    with_lgfi = Stage((1, 2, 3), use_pos_emb=True).init(jax.random.key(2), x)["params"]
    assert sorted(with_lgfi) == ["0", "1", "2", "3"] and "pos_embd" in with_lgfi["3"]
    assert without.apply(variables, x).shape == x.shape
