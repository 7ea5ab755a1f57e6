"""Dense image kernels: depthwise 3x3 by shifted slices, align-corners resize, pooling helpers
for CBAM and coordinate attention, and torch's ConvTranspose / reflection padding in NHWC."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tofjax.ops.reduce import max_reduce


def depthwise_conv3x3(x: jax.Array, kernel: jax.Array, dilation: int = 1) -> jax.Array:
    """Depthwise 3x3 convolution, stride 1, zero padding `dilation` (same size output).

    Computed as a sum of nine shifted slices of the padded input: on CPU this is ~20x faster
    than `conv_general_dilated` with `feature_group_count`, gradients included.

    Args:
      x: (B, H, W, C).
      kernel: (3, 3, C), kernel[a, b, c] multiplies x[y - d + a d, x - d + b d, c].
      dilation: d >= 1.
    Returns:
      (B, H, W, C).
    """
    _, h, w, _ = x.shape
    d = dilation
    padded = jnp.pad(x, ((0, 0), (d, d), (d, d), (0, 0)))
    out = jnp.zeros_like(x)
    for a in range(3):
        for b in range(3):
            out = out + padded[:, a * d: a * d + h, b * d: b * d + w, :] * kernel[a, b]
    return out


def max_pool2x2(x: jax.Array) -> jax.Array:
    """2x2 max pool, stride 2, floor: (B, H, W, C) -> (B, H//2, W//2, C).

    Used on inputs only (no gradient flows), so the plain reduction is safe here."""
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def resize_bilinear_align_corners(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Bilinear resize with align_corners=True (torch F.interpolate): (B, H, W, C) -> (B, h, w, C).

    Identity when the size already matches.
    """
    _, h_in, w_in, _ = x.shape
    h_out, w_out = size
    if (h_in, w_in) == (h_out, w_out):
        return x

    def coords(n_in, n_out):
        if n_out == 1:
            return jnp.zeros((1,), x.dtype)
        return jnp.arange(n_out, dtype=x.dtype) * ((n_in - 1) / (n_out - 1))

    def interp(arr, pos, axis, n_in):
        lo = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, n_in - 1)
        hi = jnp.clip(lo + 1, 0, n_in - 1)
        frac = pos - lo.astype(x.dtype)
        shape = [1] * arr.ndim
        shape[axis] = -1
        frac = frac.reshape(shape)
        return jnp.take(arr, lo, axis=axis) * (1 - frac) + jnp.take(arr, hi, axis=axis) * frac

    x = interp(x, coords(h_in, h_out), 1, h_in)
    return interp(x, coords(w_in, w_out), 2, w_in)


def channel_pools(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """CBAM channel-attention inputs: global average and max over H, W -> two (B, 1, 1, C).

    The max is `ops.reduce.max_reduce`: its gradient is exact under jit (see there)."""
    return jnp.mean(x, axis=(1, 2), keepdims=True), max_reduce(x, (1, 2), keepdims=True)


def spatial_pools(x: jax.Array) -> jax.Array:
    """CBAM spatial-attention input: [mean over C, max over C] -> (B, H, W, 2)."""
    return jnp.concatenate([jnp.mean(x, axis=-1, keepdims=True),
                            max_reduce(x, -1, keepdims=True)], axis=-1)


def coordinate_pools(x: jax.Array) -> jax.Array:
    """Coordinate-attention pooling: average over W per row, then over H per column,
    concatenated along one spatial axis: (B, H, W, C) -> (B, H + W, 1, C)."""
    return jnp.concatenate([jnp.mean(x, axis=2), jnp.mean(x, axis=1)], axis=1)[:, :, None, :]


def reflection_pad1(x: jax.Array) -> jax.Array:
    """Reflection padding by one pixel on H and W (torch ReflectionPad2d(1)): (B, H+2, W+2, C)."""
    return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")


def conv_transpose_3x3_s2(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """torch ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1), no bias, in NHWC.

    Args:
      x: (B, H, W, Cin).
      kernel: (3, 3, Cin, Cout), the torch weight (Cin, Cout, kh, kw) transposed to
        (kh, kw, Cin, Cout) without flipping; the flip of the transposed convolution is done here.
    Returns:
      (B, 2H, 2W, Cout).
    """
    flipped = kernel[::-1, ::-1]
    return jax.lax.conv_general_dilated(
        x, flipped, window_strides=(1, 1), padding=((1, 2), (1, 2)), lhs_dilation=(2, 2),
        dimension_numbers=("NHWC", "HWIO", "NHWC"))
