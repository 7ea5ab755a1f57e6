"""models.batched_init: the deferred threefry key computes what threefry computes, and a batched
init gives `jax.jit(model.init)`'s variables bit for bit, from two threefry loops instead of
two per random tensor."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.models import batched_init
from tofjax.models.initializers import Inits
from tofjax.models.toformer import ToFormer, example_batch, model_config

RAW_KEYS = [jax.random.PRNGKey(0), jax.random.PRNGKey(12345), jax.random.key_data(jax.random.key(2**31 + 7))]


def key_pair(key):
    """The threefry key pair a DEFERRED_THREEFRY key stands for (its pending fold_in hashed)."""
    return np.asarray(jnp.stack(batched_init._key_pair(jax.random.key_data(key))))


@pytest.mark.parametrize("raw", RAW_KEYS)
def test_deferred_key_computes_what_threefry_computes(raw):
    raw_typed = jax.random.wrap_key_data(raw)
    deferred = batched_init.deferred_key(raw)

    # fold_in, twice (the second hashes the first's pending word), then split and draw.
    for a, b in ((raw_typed, deferred), (jax.random.fold_in(raw_typed, 7), jax.random.fold_in(deferred, 7)),
                 (jax.random.fold_in(jax.random.fold_in(raw_typed, 7), 2**32 - 1),
                  jax.random.fold_in(jax.random.fold_in(deferred, 7), 2**32 - 1))):
        np.testing.assert_array_equal(key_pair(b), jax.random.key_data(a))
        split_a, split_b = jax.random.split(a, (2, 3)), jax.random.split(b, (2, 3))
        np.testing.assert_array_equal(jax.random.key_data(split_b)[..., :2], jax.random.key_data(split_a))
        for bits in (8, 16, 32):
            np.testing.assert_array_equal(jax.random.bits(b, (5, 7), f"uint{bits}"),
                                          jax.random.bits(a, (5, 7), f"uint{bits}"))
        np.testing.assert_array_equal(jax.random.uniform(b, (33,), minval=-0.3, maxval=2.0),
                                      jax.random.uniform(a, (33,), minval=-0.3, maxval=2.0))
        np.testing.assert_array_equal(jax.random.normal(b, (4, 9)), jax.random.normal(a, (4, 9)))
        np.testing.assert_array_equal(jax.random.truncated_normal(b, -2, 2, (17,)),
                                      jax.random.truncated_normal(a, -2, 2, (17,)))


class EveryInitializer(nn.Module):
    """One parameter per random initialiser of models.initializers, for one scheme and part."""
    inits: Inits

    @nn.compact
    def __call__(self, x):
        shapes = {"conv": (3, 3, 5, 4), "dense": (6, 3), "depthwise": (3, 3, 5), "transposed": (2, 2, 4, 3)}
        total = jnp.zeros(())
        for layout, shape in shapes.items():
            total += jnp.sum(self.param(f"{layout}_kernel", self.inits.kernel(layout), shape))
        total += jnp.sum(self.param("bias", self.inits.bias(45), (4,)))
        total += jnp.sum(self.param("offset_mask", self.inits.dcn_offset_mask_kernel(), (6, 27)))
        total += jnp.sum(self.param("ones", nn.initializers.ones, (3,)))  # not deferrable: drawn as is
        return x * total


@pytest.mark.parametrize("scheme", ["reference", "flax"])
@pytest.mark.parametrize("part", ["encoder", "decoder"])
def test_every_initializer_draws_the_same_batched(scheme, part):
    module = EveryInitializer(Inits(scheme=scheme, part=part))
    x = jnp.ones((2,))
    for raw in RAW_KEYS[:2] + [jax.random.key(5)]:  # raw keys, and a typed one
        plain = jax.jit(module.init)(raw, x)
        batched = batched_init.jitted_init(module)(raw, x)
        assert jax.tree.structure(batched) == jax.tree.structure(plain)
        for path, value in jax.tree_util.tree_leaves_with_path(plain):
            got = batched
            for p in path:
                got = got[p.key]
            np.testing.assert_array_equal(got, value, err_msg=jax.tree_util.keystr(path))


def test_batched_init_compiles_two_threefry_loops():
    """The point of it: XLA:CPU makes one while loop per threefry call; batched there are two
    (all fold_ins, all draws), whatever the number of random tensors (here 6)."""
    module = EveryInitializer(Inits(scheme="reference", part="encoder"))
    x = jnp.ones((2,))
    loops = lambda fn: fn.lower(RAW_KEYS[0], x).compile().as_text().count(" while(")  # noqa: E731
    assert loops(jax.jit(module.init)) >= 12
    assert loops(batched_init.jitted_init(module)) == 2


def test_only_a_threefry_key_is_taken():
    with pytest.raises(TypeError, match="needs a threefry2x32 key"):
        batched_init.deferred_key(jax.random.key(0, impl="rbg"))


def test_a_draw_key_serves_one_draw():
    carrier = batched_init._bits_carrier(6)
    key = jax.random.wrap_key_data(jnp.arange(6, dtype=jnp.uint32), impl=carrier)
    np.testing.assert_array_equal(jax.random.bits(key, (2, 3)), np.arange(6).reshape(2, 3))
    with pytest.raises(TypeError, match="exactly one draw"):
        jax.random.split(key)
    with pytest.raises(TypeError, match="of 6 words asked for 32-bit bits of shape \\(7,\\)"):
        jax.random.bits(key, (7,))


def test_full_model_init_is_jit_model_init_bit_for_bit():
    """ToFormer (row F, the reference scheme) tensor by tensor: every trained number depends on it."""
    model = ToFormer(model_config())
    batch = example_batch(1, 16, 16, 32)
    raw = jax.random.PRNGKey(3)
    plain = jax.jit(lambda k, b: model.init({"params": k}, b, train=False))(raw, batch)
    batched = batched_init.jitted_init(model, train=False)(raw, batch)
    plain_leaves = jax.tree_util.tree_leaves_with_path(plain)
    assert jax.tree.structure(batched) == jax.tree.structure(plain)
    assert len(plain_leaves) == 509  # parameters and BatchNorm statistics (test_initializers)
    for (path, want), got in zip(plain_leaves, jax.tree.leaves(batched)):
        np.testing.assert_array_equal(got, want, err_msg=jax.tree_util.keystr(path))
