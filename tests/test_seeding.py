"""Per-source seeds (tofjax.seeding): each source of randomness takes its own seed when given one
and config.seed otherwise, and moving one source's seed moves that source alone."""

from __future__ import annotations

import jax
import ml_collections
import numpy as np
import pytest

from tofjax.data.pipeline import ProcessRecord
from tofjax.errors import ConfigError
from tofjax.seeding import SEED_SOURCES, source_seeds, uses_own_seeds
from tofjax.training import train


def _config(seed=5, **own):
    c = ml_collections.ConfigDict()
    c.seed = seed
    c.seed_sources = ml_collections.ConfigDict({s: own.get(s, -1) for s in SEED_SOURCES})
    return c


def test_every_source_defaults_to_the_seed_and_takes_its_own():
    assert source_seeds(_config()) == {s: 5 for s in SEED_SOURCES}
    assert not uses_own_seeds(_config())
    own = _config(data_order=2, step_keys=0)
    assert source_seeds(own) == {"init": 5, "data_order": 2, "augmentation": 5, "step_keys": 0}
    assert uses_own_seeds(own)
    bare = ml_collections.ConfigDict({"seed": 3})  # a config written before seed_sources existed
    assert source_seeds(bare) == {s: 3 for s in SEED_SOURCES}


def test_bad_seed_sources_are_one_line_errors():
    with pytest.raises(ConfigError, match=r"config.seed_sources.init=-2"):
        source_seeds(_config(init=-2))
    c = _config()
    c.seed_sources.dropout = 1
    with pytest.raises(ConfigError, match=r"unknown source\(s\) \['dropout'\]"):
        source_seeds(c)


def test_the_keys_of_the_seed_are_unchanged_and_each_source_moves_its_own_key():
    # The keys a run drew before seed_sources existed: split(PRNGKey(seed)).
    init, base = jax.random.split(jax.random.PRNGKey(5))
    k_init, k_base = train.run_keys(_config())
    np.testing.assert_array_equal(np.asarray(k_init), np.asarray(init))
    np.testing.assert_array_equal(np.asarray(k_base), np.asarray(base))
    moved_init = train.run_keys(_config(init=7))
    assert not np.array_equal(np.asarray(moved_init[0]), np.asarray(init))
    np.testing.assert_array_equal(np.asarray(moved_init[1]), np.asarray(base))
    moved_steps = train.run_keys(_config(step_keys=7))
    np.testing.assert_array_equal(np.asarray(moved_steps[0]), np.asarray(init))
    assert not np.array_equal(np.asarray(moved_steps[1]), np.asarray(base))


class _Records:
    """A stand-in source: record i is a constant map of value i."""

    def __len__(self):
        return 10

    def load(self, i):
        h, w = 8, 8
        rng = np.random.default_rng(i)
        return {"rgb": np.full((h, w, 3), i, np.uint8), "tof": rng.uniform(1, 3, (h, w)).astype(np.float32),
                "visual": None, "gt": rng.uniform(1, 5, (h, w)).astype(np.float32),
                "K": np.array([8.0, 8.0, 4.0, 4.0])}


def _records(seed, order_seed=None):
    return ProcessRecord(_Records(), num_points=4, seed=seed, train=True, visual_keep_fraction=1.0,
                         augment_cfg=None, max_depth=10.0, order_seed=order_seed)


def test_the_order_seed_moves_the_shuffling_alone():
    base, other_order, other_draws = _records(0), _records(0, order_seed=1), _records(1, order_seed=0)
    order = [base.record_for(i) for i in range(20)]  # two epochs
    assert [other_draws.record_for(i) for i in range(20)] == order  # the draws' seed keeps the order
    moved = [other_order.record_for(i) for i in range(20)]
    assert moved != order and sorted(moved[:10]) == sorted(order[:10])  # another permutation
    # ... while a record's draws (augmentation, point subsample) at an epoch stay the same.
    pos = {rec: i for i, rec in enumerate(moved)}
    for i, rec in enumerate(order[:10]):
        a, b = base(i), other_order(pos[rec])
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    c = other_draws(0)
    assert not all(np.array_equal(base(0)[k], c[k]) for k in c)  # the draws' seed moves the draws
