"""Channel-wise cross-covariance attention (XCA, MXCA) and the Fourier positional encoding."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def l2_normalize(x: jax.Array, axis: int, eps: float = 1e-12) -> jax.Array:
    """x / max(|x|_2, eps) along `axis` (torch.nn.functional.normalize)."""
    norm = jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return x / jnp.maximum(norm, eps)


def cross_covariance_attention(q: jax.Array, k: jax.Array, v: jax.Array,
                               temperature: jax.Array) -> jax.Array:
    """XCA: attention between channels instead of tokens.

    Args:
      q, k, v: (B, heads, d, N), d = channels per head, N tokens.
      temperature: (heads, 1, 1) learned scale of the logits.
    Returns:
      (B, heads, d, N): `softmax((q^ k^T) * temperature) @ v`, q^ and k^ L2-normalised over N;
      the attention matrix is (d x d) per head, so the cost is linear in N.
    """
    q = l2_normalize(q, axis=-1)
    k = l2_normalize(k, axis=-1)
    logits = jnp.einsum("bhcn,bhdn->bhcd", q, k) * temperature
    attn = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhcd,bhdn->bhcn", attn, v)


def split_heads(qkv: jax.Array, num_heads: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(B, N, 3C) fused projection -> q, k, v each (B, heads, C/heads, N).

    The reference's channel order of the fused projection is [3][heads][C/heads].
    """
    b, n, c3 = qkv.shape
    d = c3 // (3 * num_heads)
    qkv = qkv.reshape(b, n, 3, num_heads, d).transpose(2, 0, 3, 4, 1)
    return qkv[0], qkv[1], qkv[2]


def merge_heads(x: jax.Array) -> jax.Array:
    """(B, heads, d, N) -> (B, N, heads * d), channel index head * d + c."""
    b, h, d, n = x.shape
    return x.transpose(0, 3, 1, 2).reshape(b, n, h * d)


def fourier_position_encoding(height: int, width: int, hidden: int = 32,
                              temperature: float = 10000.0) -> jax.Array:
    """Fourier features of the pixel grid -> (H, W, 2 * hidden), channels [pos_y | pos_x].

    embed = (index + 1) / (size + 1e-6) * 2 pi; dim_t[i] = temperature^(2 floor(i/2) / hidden);
    per axis the channels interleave sin (even i) and cos (odd i): sin0, cos1, sin2, cos3, ...
    """
    eps, scale = 1e-6, 2.0 * math.pi
    y_embed = (jnp.arange(height, dtype=jnp.float32) + 1.0) / (height + eps) * scale
    x_embed = (jnp.arange(width, dtype=jnp.float32) + 1.0) / (width + eps) * scale
    i = jnp.arange(hidden, dtype=jnp.float32)
    dim_t = temperature ** (2.0 * jnp.floor(i / 2.0) / hidden)

    def encode(embed):
        pos = embed[:, None] / dim_t  # (L, hidden)
        return jnp.stack([jnp.sin(pos[:, 0::2]), jnp.cos(pos[:, 1::2])], axis=-1).reshape(-1, hidden)

    pos_y = jnp.broadcast_to(encode(y_embed)[:, None, :], (height, width, hidden))
    pos_x = jnp.broadcast_to(encode(x_embed)[None, :, :], (height, width, hidden))
    return jnp.concatenate([pos_y, pos_x], axis=-1)
