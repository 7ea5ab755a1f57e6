"""tofjax.ops.knn against an explicit numpy loop over query/candidate pairs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.ops.knn import knn, knn_blocked


def _loop_knn(feat, k, mask=None):
    """Reference: for every valid query, the k nearest valid candidates by float64 squared
    distance, nearest first; slots beyond the number of valid candidates hold the query itself.
    Also returns the sorted squared distances (inf in filler slots) and the smallest gap between
    consecutive sorted distances up to the k-th place (to check the problem is free of ties)."""
    feat = np.asarray(feat, np.float64)
    b, n, c = feat.shape
    mask = np.ones((b, n), bool) if mask is None else np.asarray(mask, bool)
    idx = np.zeros((b, n, k), np.int64)
    dist = np.full((b, n, k), np.inf)
    min_gap = np.inf
    for bb in range(b):
        for i in range(n):
            cand = []
            for j in range(n):
                if not mask[bb, j]:
                    continue
                d2 = 0.0
                for ch in range(c):
                    diff = feat[bb, i, ch] - feat[bb, j, ch]
                    d2 += diff * diff
                cand.append((d2, j))
            cand.sort()
            take = min(k, len(cand))
            for slot in range(k):
                if slot < take:
                    dist[bb, i, slot], idx[bb, i, slot] = cand[slot]
                else:
                    idx[bb, i, slot] = i
            upto = min(k + 1, len(cand))
            for s in range(1, upto):
                if mask[bb, i]:
                    min_gap = min(min_gap, cand[s][0] - cand[s - 1][0])
    return idx, dist, min_gap


def _sq_dist(feat, bb, i, j):
    f = np.asarray(feat, np.float64)
    return float(np.sum((f[bb, i] - f[bb, j]) ** 2))


def _check_against_loop(out, feat, k, mask=None):
    out = np.asarray(out)
    ref_idx, ref_dist, gap = _loop_knn(feat, k, mask)
    assert gap > 5e-5, "test data has near-ties; pick another seed"
    b, n, _ = feat.shape
    m = np.ones((b, n), bool) if mask is None else np.asarray(mask, bool)
    assert out.shape == (b, n, k) and out.dtype == np.int32
    for bb in range(b):
        for i in range(n):
            if not m[bb, i]:
                continue  # the neighbours of a padded query are irrelevant
            # Same neighbours in the same (nearest-first) order.
            np.testing.assert_array_equal(out[bb, i], ref_idx[bb, i], err_msg=f"b={bb} i={i}")
            got = [(_sq_dist(feat, bb, i, j) if s < m[bb].sum() else np.inf)
                   for s, j in enumerate(out[bb, i])]
            np.testing.assert_allclose(got, ref_dist[bb, i], rtol=1e-6, atol=1e-6)


def _features(seed, b=2, n=40, c=5):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, n, c)).astype(np.float32)


def test_knn_matches_loop_unmasked():
    feat = _features(0)
    k = 7
    out = np.asarray(knn(jnp.asarray(feat), k))
    _check_against_loop(out, feat, k)
    # The point itself is included, and is its own nearest neighbour.
    np.testing.assert_array_equal(out[:, :, 0], np.broadcast_to(np.arange(40), (2, 40)))


def _masked_case(seed):
    """Batch 0: 25 of 40 valid, padded points sit right next to valid ones (they would be the
    nearest neighbours if they were not masked). Batch 1: only 4 valid points, fewer than k."""
    rng = np.random.default_rng(seed)
    feat = rng.normal(size=(2, 40, 5)).astype(np.float32)
    mask = np.zeros((2, 40), bool)
    mask[0, rng.permutation(40)[:25]] = True
    mask[1, rng.permutation(40)[:4]] = True
    for bb in range(2):
        valid = np.flatnonzero(mask[bb])
        for j in np.flatnonzero(~mask[bb]):
            src = valid[j % len(valid)]
            feat[bb, j] = feat[bb, src] + 1e-3 * rng.normal(size=5).astype(np.float32)
    return feat, mask


def test_knn_masked_points_never_selected():
    feat, mask = _masked_case(1)
    k = 7
    out = np.asarray(knn(jnp.asarray(feat), k, jnp.asarray(mask)))
    _check_against_loop(out, feat, k, mask)
    for bb in range(2):
        for i in np.flatnonzero(mask[bb]):
            assert mask[bb, out[bb, i]].all(), (bb, i, out[bb, i])
            assert out[bb, i, 0] == i
    # Batch 1 has 4 valid points < k = 7: four real neighbours then the query three times.
    for i in np.flatnonzero(mask[1]):
        assert sorted(out[1, i, :4].tolist()) == sorted(np.flatnonzero(mask[1]).tolist())
        np.testing.assert_array_equal(out[1, i, 4:], [i, i, i])


def test_knn_mask_all_true_equals_none():
    feat = _features(2)
    a = knn(jnp.asarray(feat), 5)
    b = knn(jnp.asarray(feat), 5, jnp.ones((2, 40), bool))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_knn_k_equals_n_and_too_large():
    feat = _features(3, b=1, n=9, c=3)
    out = knn(jnp.asarray(feat), 9)
    _check_against_loop(out, feat, 9)
    with pytest.raises(ValueError):
        knn(jnp.asarray(feat), 10)
    with pytest.raises(ValueError):
        knn_blocked(jnp.asarray(feat), 10, block_size=4)


@pytest.mark.parametrize("block_size", [1, 7, 8, 13, 40, 64])
def test_knn_blocked_equals_knn(block_size):
    feat = _features(4)
    feat_m, mask = _masked_case(5)
    k = 6
    np.testing.assert_array_equal(np.asarray(knn_blocked(jnp.asarray(feat), k, block_size=block_size)),
                                  np.asarray(knn(jnp.asarray(feat), k)))
    blocked = np.asarray(knn_blocked(jnp.asarray(feat_m), k, jnp.asarray(mask), block_size=block_size))
    dense = np.asarray(knn(jnp.asarray(feat_m), k, jnp.asarray(mask)))
    np.testing.assert_array_equal(blocked[mask], dense[mask])
    _check_against_loop(blocked, feat_m, k, mask)


def test_knn_jit():
    feat, mask = _masked_case(6)
    k = 5
    f = jax.jit(knn, static_argnames=("k",))
    g = jax.jit(knn_blocked, static_argnames=("k", "block_size"))
    a = np.asarray(f(jnp.asarray(feat), k=k, mask=jnp.asarray(mask)))
    b = np.asarray(g(jnp.asarray(feat), k=k, mask=jnp.asarray(mask), block_size=16))
    _check_against_loop(a, feat, k, mask)
    np.testing.assert_array_equal(a[mask], b[mask])
    np.testing.assert_array_equal(a[mask], np.asarray(knn(jnp.asarray(feat), k, jnp.asarray(mask)))[mask])


def test_knn_blocked_large_runs():
    rng = np.random.default_rng(7)
    n, c, k = 4096, 16, 20
    feat = rng.normal(size=(1, n, c)).astype(np.float32)
    out = np.asarray(jax.jit(knn_blocked, static_argnames=("k", "block_size"))(
        jnp.asarray(feat), k=k, block_size=256))
    assert out.shape == (1, n, k)
    assert out.min() >= 0 and out.max() < n
    np.testing.assert_array_equal(out[0, :, 0], np.arange(n))
    # Spot-check a few queries against a vectorised float64 reference.
    f64 = feat[0].astype(np.float64)
    for i in rng.choice(n, size=5, replace=False):
        d2 = np.sum((f64 - f64[i]) ** 2, axis=1)
        ref = np.argsort(d2, kind="stable")[:k]
        np.testing.assert_array_equal(np.sort(out[0, i]), np.sort(ref))
