"""Batch-normalisation statistics as torch's BatchNorm2d computes them (two-pass, masked)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def batch_moments(x: jax.Array, mask: jax.Array | None = None
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-channel mean and biased variance over every axis but the last.

    Two passes (the mean first, then the mean squared deviation), as torch does, rather than
    E[x^2] - E[x]^2, which loses digits when |mean| >> std.

    Args:
      x: (..., C) activations.
      mask: optional bool array broadcastable to x's leading shape + (1,): only True
        positions are counted (EdgeConv's padding points).
    Returns:
      mean (C,), biased variance (C,), and the number of values per channel n (scalar float),
      from which the unbiased variance is var * n / (n - 1).
    """
    axes = tuple(range(x.ndim - 1))
    if mask is None:
        n = jnp.asarray(float(x.size // x.shape[-1]), x.dtype)
        mean = jnp.mean(x, axis=axes)
        var = jnp.mean(jnp.square(x - mean), axis=axes)
        return mean, var, n
    m = jnp.broadcast_to(mask, x.shape[:-1] + (1,)).astype(x.dtype)
    n = jnp.sum(m)
    safe_n = jnp.maximum(n, 1.0)
    mean = jnp.sum(x * m, axis=axes) / safe_n
    var = jnp.sum(jnp.square(x - mean) * m, axis=axes) / safe_n
    return mean, var, n


def unbiased(var: jax.Array, n: jax.Array) -> jax.Array:
    """Biased variance of n values -> unbiased (torch's running_var update); n <= 1 keeps var."""
    return var * jnp.where(n > 1, n / jnp.maximum(n - 1, 1.0), 1.0)
