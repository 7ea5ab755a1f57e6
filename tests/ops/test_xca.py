"""tofjax.ops.xca (cross-covariance attention, head split/merge, Fourier encoding) vs loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.ops.xca import (cross_covariance_attention, fourier_position_encoding, l2_normalize,
                            merge_heads, split_heads)

# Eager op-by-op dispatch compiles every primitive separately; jitted wrappers are much faster.
_xca = jax.jit(cross_covariance_attention)
_fourier = jax.jit(fourier_position_encoding, static_argnums=(0, 1, 2, 3))


def _loop_xca(q, k, v, temperature, eps=1e-12):
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    b, heads, d, n = q.shape
    out = np.zeros_like(v)
    for bb in range(b):
        for h in range(heads):
            qn = np.zeros((d, n))
            kn = np.zeros((d, n))
            for c in range(d):  # L2-normalise each channel along the token axis
                qnorm = math.sqrt(sum(q[bb, h, c, t] ** 2 for t in range(n)))
                knorm = math.sqrt(sum(k[bb, h, c, t] ** 2 for t in range(n)))
                for t in range(n):
                    qn[c, t] = q[bb, h, c, t] / max(qnorm, eps)
                    kn[c, t] = k[bb, h, c, t] / max(knorm, eps)
            temp = float(np.asarray(temperature).reshape(-1)[h])
            for c in range(d):
                logits = [sum(qn[c, t] * kn[e, t] for t in range(n)) * temp for e in range(d)]
                mx = max(logits)
                ex = [math.exp(l - mx) for l in logits]
                s = sum(ex)
                attn = [x / s for x in ex]  # softmax over the last axis of the (d x d) matrix
                for t in range(n):
                    out[bb, h, c, t] = sum(attn[e] * v[bb, h, e, t] for e in range(d))
    return out


def test_cross_covariance_attention_loop():
    rng = np.random.default_rng(30)
    b, heads, d, n = 2, 3, 4, 10
    q = rng.normal(size=(b, heads, d, n)).astype(np.float32)
    k = rng.normal(size=(b, heads, d, n)).astype(np.float32)
    v = rng.normal(size=(b, heads, d, n)).astype(np.float32)
    temperature = np.array([0.5, 2.0, 7.0], np.float32).reshape(heads, 1, 1)
    got = np.asarray(_xca(*map(jnp.asarray, (q, k, v, temperature))))
    assert got.shape == (b, heads, d, n)
    np.testing.assert_allclose(got, _loop_xca(q, k, v, temperature), rtol=1e-5, atol=1e-5)


def test_cross_covariance_attention_zero_channel_uses_eps():
    rng = np.random.default_rng(31)
    q = rng.normal(size=(1, 2, 3, 6)).astype(np.float32)
    k = rng.normal(size=(1, 2, 3, 6)).astype(np.float32)
    v = rng.normal(size=(1, 2, 3, 6)).astype(np.float32)
    q[0, 0, 1] = 0.0  # zero query channel -> zero logits -> uniform attention row
    k[0, 1, 2] = 0.0
    temperature = np.array([3.0, 1.5], np.float32).reshape(2, 1, 1)
    got = np.asarray(_xca(*map(jnp.asarray, (q, k, v, temperature))))
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, _loop_xca(q, k, v, temperature), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[0, 0, 1], v[0, 0].mean(axis=0), rtol=1e-5, atol=1e-6)


def test_l2_normalize_loop():
    x = np.array([[3.0, 4.0], [0.0, 0.0], [1e-14, 0.0]], np.float32)
    got = np.asarray(l2_normalize(jnp.asarray(x), axis=-1))
    np.testing.assert_allclose(got[0], [0.6, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(got[1], [0.0, 0.0])
    np.testing.assert_allclose(got[2], [1e-14 / 1e-12, 0.0], rtol=1e-5)  # max(norm, eps)


def test_split_heads_channel_order():
    rng = np.random.default_rng(32)
    b, n, heads, d = 2, 5, 3, 4
    c = heads * d
    qkv = rng.normal(size=(b, n, 3 * c)).astype(np.float32)
    outs = [np.asarray(a) for a in split_heads(jnp.asarray(qkv), heads)]
    for which in range(3):
        assert outs[which].shape == (b, heads, d, n)
        for bb in range(b):
            for h in range(heads):
                for ch in range(d):
                    for t in range(n):
                        assert outs[which][bb, h, ch, t] == qkv[bb, t, which * c + h * d + ch]


def test_merge_heads_channel_order_and_roundtrip():
    rng = np.random.default_rng(33)
    b, heads, d, n = 2, 3, 4, 5
    x = rng.normal(size=(b, heads, d, n)).astype(np.float32)
    got = np.asarray(merge_heads(jnp.asarray(x)))
    assert got.shape == (b, n, heads * d)
    for bb in range(b):
        for h in range(heads):
            for ch in range(d):
                for t in range(n):
                    assert got[bb, t, h * d + ch] == x[bb, h, ch, t]
    # split then merge each of q, k, v gives back the corresponding third of the projection.
    qkv = rng.normal(size=(b, n, 3 * heads * d)).astype(np.float32)
    for which, part in enumerate(split_heads(jnp.asarray(qkv), heads)):
        np.testing.assert_array_equal(np.asarray(merge_heads(part)),
                                      qkv[..., which * heads * d:(which + 1) * heads * d])


def _loop_fourier(height, width, hidden=32, temperature=10000.0):
    out = np.zeros((height, width, 2 * hidden), np.float64)
    for r in range(height):
        for c in range(width):
            y_embed = (r + 1) / (height + 1e-6) * 2 * math.pi
            x_embed = (c + 1) / (width + 1e-6) * 2 * math.pi
            for i in range(hidden):
                dim_t = temperature ** (2 * (i // 2) / hidden)
                fn = math.sin if i % 2 == 0 else math.cos  # sin0, cos1, sin2, cos3, ...
                out[r, c, i] = fn(y_embed / dim_t)          # pos_y first
                out[r, c, hidden + i] = fn(x_embed / dim_t)  # then pos_x
    return out


def test_fourier_position_encoding_loop():
    got = np.asarray(_fourier(5, 7))
    assert got.shape == (5, 7, 64)
    np.testing.assert_allclose(got, _loop_fourier(5, 7), rtol=0, atol=2e-6)
    got8 = np.asarray(_fourier(3, 4, 8, 100.0))
    np.testing.assert_allclose(got8, _loop_fourier(3, 4, 8, 100.0), rtol=0, atol=2e-6)


def test_xca_gradient_finite():
    rng = np.random.default_rng(34)
    q, k, v = (jnp.asarray(rng.normal(size=(1, 2, 4, 6)).astype(np.float32)) for _ in range(3))
    temp = jnp.asarray(np.array([1.0, 4.0], np.float32).reshape(2, 1, 1))
    grads = jax.jit(jax.grad(lambda *a: jnp.sum(cross_covariance_attention(*a) ** 2), argnums=(0, 1, 2, 3)))(
        q, k, v, temp)
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()
