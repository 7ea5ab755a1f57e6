"""k-nearest neighbours in feature space, as jittable top-k over squared distances.

The distance is computed the way the reference's DGCNN code does, `-|x_i|^2 + 2 x_i.x_j - |x_j|^2`
(a *negated* squared distance, largest = nearest), so that ties at the k-th place break the same
way as often as float32 allows. Padded points (mask False) are never selected: their column gets
-inf, and a query with fewer than k valid candidates repeats itself in the empty slots (a
duplicate of the self edge, which leaves a max over neighbours unchanged).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def negative_squared_distances(queries: jax.Array, points: jax.Array) -> jax.Array:
    """(B, M, C), (B, N, C) -> (B, M, N): `-|q|^2 + 2 q.p - |p|^2`, float32, reference order."""
    inner = -2.0 * jnp.einsum("bmc,bnc->bmn", queries, points, precision=jax.lax.Precision.HIGHEST)
    qq = jnp.sum(queries * queries, axis=-1)[:, :, None]
    pp = jnp.sum(points * points, axis=-1)[:, None, :]
    return (-pp - inner) - qq


def _select(neg_dist: jax.Array, query_ids: jax.Array, valid: jax.Array, k: int) -> jax.Array:
    """Top-k of (B, M, N) negated distances with invalid columns excluded -> (B, M, k) int32."""
    neg_dist = jnp.where(valid[:, None, :], neg_dist, -jnp.inf)
    values, idx = jax.lax.top_k(neg_dist, k)
    # Fewer than k valid candidates: fill the empty slots with the query itself.
    return jnp.where(jnp.isneginf(values), query_ids[None, :, None], idx).astype(jnp.int32)


def knn(features: jax.Array, k: int, mask: jax.Array | None = None) -> jax.Array:
    """Indices of the k nearest valid points of every point (itself included when valid).

    Args:
      features: (B, N, C) float32 point features.
      k: number of neighbours, k <= N.
      mask: (B, N) bool, True for real points; None = all valid.
    Returns:
      (B, N, k) int32 indices into N, nearest first. Memory O(B * N^2).
    """
    b, n, _ = features.shape
    if k > n:
        raise ValueError(f"knn: k={k} exceeds the number of points N={n}")
    valid = jnp.ones((b, n), bool) if mask is None else mask.astype(bool)
    neg_dist = negative_squared_distances(features, features)
    return _select(neg_dist, jnp.arange(n), valid, k)


def knn_blocked(features: jax.Array, k: int, mask: jax.Array | None = None,
                block_size: int = 1024) -> jax.Array:
    """Same result as `knn`, computed `block_size` queries at a time: memory O(B * N * block).

    With N = 16384 and block 1024 the live distance block is 64 MiB per batch element, so large
    point sets fit in a few GB where the dense (N, N) matrix would not.

    Args/Returns: as `knn`; N need not be a multiple of block_size (the last block is padded).
    """
    b, n, c = features.shape
    if k > n:
        raise ValueError(f"knn_blocked: k={k} exceeds the number of points N={n}")
    valid = jnp.ones((b, n), bool) if mask is None else mask.astype(bool)
    block_size = max(1, min(block_size, n))
    num_blocks = -(-n // block_size)
    padded = num_blocks * block_size
    queries = jnp.pad(features, ((0, 0), (0, padded - n), (0, 0)))
    queries = queries.reshape(b, num_blocks, block_size, c).transpose(1, 0, 2, 3)
    starts = jnp.arange(num_blocks) * block_size

    def one_block(args):
        q, start = args
        neg_dist = negative_squared_distances(q, features)
        return _select(neg_dist, start + jnp.arange(block_size), valid, k)

    idx = jax.lax.map(one_block, (queries, starts))  # (num_blocks, B, block, k)
    return idx.transpose(1, 0, 2, 3).reshape(b, padded, k)[:, :n]
