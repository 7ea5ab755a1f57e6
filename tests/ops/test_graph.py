"""tofjax.ops.graph (DGCNN edge features) against explicit loops."""

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.ops.graph import edge_features, gather_neighbours
from tofjax.ops.knn import knn


def _loop_edges(feat, idx):
    b, n, c = feat.shape
    k = idx.shape[2]
    out = np.zeros((b, n, k, 2 * c), np.float64)
    for bb in range(b):
        for i in range(n):
            for s in range(k):
                j = idx[bb, i, s]
                for ch in range(c):
                    out[bb, i, s, ch] = feat[bb, j, ch] - feat[bb, i, ch]  # f_j - f_i first
                    out[bb, i, s, c + ch] = feat[bb, i, ch]                # then f_i
    return out


def test_gather_neighbours_loop():
    rng = np.random.default_rng(10)
    feat = rng.normal(size=(2, 9, 3)).astype(np.float32)
    idx = rng.integers(0, 9, size=(2, 5, 4)).astype(np.int32)  # M = 5 queries
    got = np.asarray(gather_neighbours(jnp.asarray(feat), jnp.asarray(idx)))
    assert got.shape == (2, 5, 4, 3)
    for bb in range(2):
        for m in range(5):
            for s in range(4):
                np.testing.assert_array_equal(got[bb, m, s], feat[bb, idx[bb, m, s]])


def test_edge_features_order_by_loop():
    rng = np.random.default_rng(11)
    feat = rng.normal(size=(2, 12, 4)).astype(np.float32)
    idx = rng.integers(0, 12, size=(2, 12, 5)).astype(np.int32)
    got = np.asarray(edge_features(jnp.asarray(feat), jnp.asarray(idx)))
    assert got.shape == (2, 12, 5, 8)
    np.testing.assert_allclose(got, _loop_edges(feat, idx), rtol=0, atol=1e-6)


def test_edge_features_with_knn_self_edge_first():
    rng = np.random.default_rng(12)
    feat = rng.normal(size=(1, 16, 3)).astype(np.float32)
    idx = np.asarray(knn(jnp.asarray(feat), 4))
    got = np.asarray(edge_features(jnp.asarray(feat), jnp.asarray(idx)))
    np.testing.assert_allclose(got, _loop_edges(feat, idx), rtol=0, atol=1e-6)
    # Self edge: difference part is exactly zero, centre part is f_i.
    np.testing.assert_array_equal(got[0, :, 0, :3], 0.0)
    np.testing.assert_array_equal(got[0, :, 0, 3:], feat[0])


def test_knn_edge_features_gradient_finite():
    rng = np.random.default_rng(13)
    feat = jnp.asarray(rng.normal(size=(2, 20, 4)).astype(np.float32))
    mask = jnp.asarray(np.arange(20)[None, :] < np.array([[20], [13]]))
    w = jnp.asarray(rng.normal(size=(8, 6)).astype(np.float32))

    def loss(f):
        idx = knn(f, 5, mask)
        e = edge_features(f, idx)                  # (B, N, k, 8)
        h = jax.nn.leaky_relu(e @ w, 0.2).max(axis=2)
        return jnp.sum(h * mask[..., None])

    g = np.asarray(jax.jit(jax.grad(loss))(feat))
    assert g.shape == feat.shape
    assert np.isfinite(g).all()
    assert np.abs(g).sum() > 0
