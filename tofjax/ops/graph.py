"""DGCNN edge features: for each point i and neighbour j, `[f_j - f_i, f_i]`."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gather_neighbours(features: jax.Array, idx: jax.Array) -> jax.Array:
    """(B, N, C) features, (B, M, k) int indices into N -> (B, M, k, C)."""
    return jax.vmap(lambda f, i: f[i])(features, idx)


def edge_features(features: jax.Array, idx: jax.Array) -> jax.Array:
    """Edge features of the kNN graph.

    Args:
      features: (B, N, C) point features.
      idx: (B, N, k) neighbour indices (e.g. from `knn`).
    Returns:
      (B, N, k, 2C): channels [0:C] are f_j - f_i, channels [C:2C] are f_i (the reference order).
    """
    neighbours = gather_neighbours(features, idx)
    centre = jnp.broadcast_to(features[:, :, None, :], neighbours.shape)
    return jnp.concatenate([neighbours - centre, centre], axis=-1)
