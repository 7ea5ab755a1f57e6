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


def _conv_same_stride1(x: jax.Array, kernel: jax.Array, padding) -> jax.Array:
    """Plain stride-1, undilated NHWC x HWIO convolution (XLA:CPU's fast path, both ways)."""
    return jax.lax.conv_general_dilated(x, kernel, window_strides=(1, 1), padding=padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


TRANSPOSED_CONV_SCOPE = "conv_transpose_3x3_s2_phases"


def conv_transpose_3x3_s2(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """torch ConvTranspose2d(k=3, stride=2, padding=1, output_padding=1), no bias, in NHWC.

    Computed per output phase (sub-pixel decomposition): with out[y] = sum over y = 2i - 1 + a
    of in[i] W[a], even rows take in[m] W[1] and odd rows in[m] W[2] + in[m + 1] W[0] (per axis),
    so the four phases (row, column parity) are stride-1 convolutions of the input with 1x1,
    1x2, 2x1 and 2x2 sub-kernels, interleaved. The direct form (an input-dilated convolution)
    and its kernel gradient (a kernel-dilated one) fall off XLA:CPU's fast convolution path
    (a naive loop at ~1 GFLOP/s); these four do not, forward or backward, and do the same
    9 multiply-adds per input pixel and tap.

    Args:
      x: (B, H, W, Cin).
      kernel: (3, 3, Cin, Cout), the torch weight (Cin, Cout, kh, kw) transposed to
        (kh, kw, Cin, Cout) without flipping.
    Returns:
      (B, 2H, 2W, Cout).
    """
    b, h, w, _ = x.shape
    cout = kernel.shape[-1]
    nxt = (2, 0)  # taps (in[m], in[m + 1]) of an odd phase use W[2], W[0]
    # The scope name marks the phases as one transposed convolution for tofjax.models.flops.
    with jax.named_scope(TRANSPOSED_CONV_SCOPE):
        p00 = _conv_same_stride1(x, kernel[1:2, 1:2], ((0, 0), (0, 0)))
        p01 = _conv_same_stride1(x, kernel[1:2][:, nxt], ((0, 0), (0, 1)))
        p10 = _conv_same_stride1(x, kernel[nxt, 1:2], ((0, 1), (0, 0)))
        p11 = _conv_same_stride1(x, kernel[nxt, :][:, nxt], ((0, 1), (0, 1)))
    even_rows = jnp.stack([p00, p01], axis=3)                   # (B, H, W, 2 col phases, C)
    odd_rows = jnp.stack([p10, p11], axis=3)
    out = jnp.stack([even_rows, odd_rows], axis=2)              # (B, H, 2, W, 2, C)
    return out.reshape(b, 2 * h, 2 * w, cout)


def conv3x3_stride2(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """torch Conv2d(k=3, stride=2, padding=1), no bias, in NHWC.

    Computed on the four parity phases of the input (space-to-depth): per axis out[m] =
    in[2m - 1] W[0] + in[2m] W[1] + in[2m + 1] W[2] = odd[m - 1] W[0] + even[m] W[1] + odd[m] W[2],
    so the output is the sum of stride-1 convolutions of the phases with 1x1, 1x2, 2x1 and 2x2
    sub-kernels. The strided form's gradients are an input-dilated and a kernel-dilated
    convolution, which XLA:CPU runs as a naive loop; these are on its fast path.

    Args:
      x: (B, H, W, Cin); odd H or W is zero-padded (same output as torch).
      kernel: (3, 3, Cin, Cout) (nn.Conv's HWIO kernel).
    Returns:
      (B, ceil(H/2), ceil(W/2), Cout).
    """
    b, h, w, c = x.shape
    x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
    phases = x.reshape(b, (h + 1) // 2, 2, (w + 1) // 2, 2, c)
    even_even, even_odd = phases[:, :, 0, :, 0], phases[:, :, 0, :, 1]
    odd_even, odd_odd = phases[:, :, 1, :, 0], phases[:, :, 1, :, 1]
    prev = (0, 2)  # taps (odd[m - 1], odd[m]) use W[0], W[2]
    out = _conv_same_stride1(even_even, kernel[1:2, 1:2], ((0, 0), (0, 0)))
    out = out + _conv_same_stride1(even_odd, kernel[1:2][:, prev], ((0, 0), (1, 0)))
    out = out + _conv_same_stride1(odd_even, kernel[prev, 1:2], ((1, 0), (0, 0)))
    return out + _conv_same_stride1(odd_odd, kernel[prev, :][:, prev], ((1, 0), (1, 0)))
