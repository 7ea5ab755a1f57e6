"""tofjax.ops.reduce.max_reduce: values and gradients against a numpy loop, and the jit bug it
exists for (a max of a train-mode BatchNorm output, as in every CBAM block)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.ops.image import channel_pools, spatial_pools
from tofjax.ops.reduce import max_reduce


def _loop_max_and_grad(x, axes, g):
    """Plain loops: max over `axes` and the gradient of sum(g * max), routed to the first max."""
    x = np.asarray(x, np.float64)
    keep = [a for a in range(x.ndim) if a not in axes]
    out_shape = [x.shape[a] for a in keep]
    value = np.zeros(out_shape)
    grad = np.zeros(x.shape)
    for out_idx in np.ndindex(*out_shape):
        best, best_at = -np.inf, None
        for red_idx in np.ndindex(*[x.shape[a] for a in axes]):  # row-major: first max wins
            full = [0] * x.ndim
            for a, i in zip(keep, out_idx):
                full[a] = i
            for a, i in zip(axes, red_idx):
                full[a] = i
            if x[tuple(full)] > best:
                best, best_at = x[tuple(full)], tuple(full)
        value[out_idx] = best
        grad[best_at] += g[out_idx]
    return value, grad


@pytest.mark.parametrize("shape,axes", [((2, 5, 4, 3), (1, 2)), ((2, 5, 4, 3), (3,)),
                                        ((3, 6, 5, 2), (2,)), ((4, 7), (0, 1))])
def test_value_and_gradient_match_loops(shape, axes):
    rng = np.random.default_rng(0)
    x = rng.normal(size=shape).astype(np.float32)
    x.flat[::7] = x.flat[0]  # ties: the gradient goes to the first maximum only
    keep_shape = [shape[a] for a in range(len(shape)) if a not in axes]
    g = rng.normal(size=keep_shape).astype(np.float32)
    value, grad = jax.jit(jax.value_and_grad(lambda x: jnp.sum(g * max_reduce(x, axes))))(x)
    ref_value, ref_grad = _loop_max_and_grad(x, axes, g)
    np.testing.assert_allclose(float(value), float(np.sum(g * ref_value)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), ref_grad, rtol=0, atol=0)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda x: max_reduce(x, axes))(x)),
                                  ref_value.astype(np.float32))
    kept = max_reduce(jnp.asarray(x), axes, keepdims=True)
    assert kept.shape == jnp.max(x, axis=axes, keepdims=True).shape


def _train_bn(x):
    mu = x.mean(axis=(0, 1, 2))
    var = ((x - mu) ** 2).mean(axis=(0, 1, 2))
    return (x - mu) * jax.lax.rsqrt(var + 1e-5)


def _issue_inputs():
    rng = np.random.default_rng(0)
    x = jnp.asarray((rng.standard_normal((1, 8, 10, 160)) * 0.5 + 0.3).astype(np.float32))
    r = jnp.asarray(rng.standard_normal((1, 8, 10, 160)).astype(np.float32))
    return x, r


def test_issue_repro_jit_gradient_equals_eager():
    """The issue's repro with the model's max: jit within float32 noise of eager (jnp.max under
    jit was ~25 % off: XLA:CPU recomputes the operand of its `x == max` test in another fusion,
    with a fused multiply-add, and the comparison fails)."""
    x, r = _issue_inputs()

    def f(x, reduce_max):
        y = _train_bn(x)
        return jnp.sum(r * jax.nn.sigmoid(reduce_max(y)) * y)

    ours = lambda y: max_reduce(y, (1, 2), keepdims=True)
    plain = lambda y: jnp.max(y, axis=(1, 2), keepdims=True)
    gj = jax.jit(jax.grad(lambda x: f(x, ours)))(x)
    with jax.disable_jit():
        ge = jax.grad(lambda x: f(x, plain))(x)
    assert float(jnp.abs(gj - ge).max() / jnp.abs(ge).max()) < 1e-5


@pytest.mark.parametrize("pool", ["channel", "spatial"])
def test_cbam_pools_jit_gradient_equals_eager(pool):
    x, r = _issue_inputs()

    def f(x):
        y = _train_bn(x)
        if pool == "channel":
            avg, mx = channel_pools(y)
            return jnp.sum(r * jax.nn.sigmoid(avg + mx) * y)
        return jnp.sum(r * jax.nn.sigmoid(spatial_pools(y).sum(-1, keepdims=True)) * y)

    gj = jax.jit(jax.grad(f))(x)
    with jax.disable_jit():
        ge = jax.grad(f)(x)
    assert float(jnp.abs(gj - ge).max() / jnp.abs(ge).max()) < 1e-5
