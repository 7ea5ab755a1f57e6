"""Bilinear sampling with zero outside, DCNv4-style grouped deformable convolution and the
modulated deformable propagation of DySPN.

Coordinates are in pixels with pixel centres at integers (row 0 is the first row's centre),
the convention of both CUDA kernels the reference uses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def corner_table(images: jax.Array) -> jax.Array:
    """The 2x2 neighbourhood of every bilinear cell, one row per cell and group.

    Args:
      images: (N, H, W, G, C), G channel groups sampled at their own positions.
    Returns:
      (N, H + 1, W + 1, G, 4, C): entry [n, i, j, g] holds the corners (i-1, j-1), (i-1, j),
      (i, j-1), (i, j) of image n, group g, zero where a corner lies outside the image.
    """
    padded = jnp.pad(images, ((0, 0), (1, 1), (1, 1), (0, 0), (0, 0)))
    return jnp.stack([padded[:, :-1, :-1], padded[:, :-1, 1:],
                      padded[:, 1:, :-1], padded[:, 1:, 1:]], axis=4)


def gather_corners(images: jax.Array, rows: jax.Array, cols: jax.Array
                   ) -> tuple[jax.Array, jax.Array]:
    """The four bilinear corners of fractional pixel positions and their weights, zero outside.

    Each corner contributes only when it lies inside the image (the rule of torchvision's
    deform_conv2d and of DCNv4), so a sample half a pixel past the border gets half the border
    value: corners are read from the zero-padded `corner_table`, one gather of a whole 2x2
    neighbourhood per sample. XLA:CPU runs a gather, and in the backward pass its scatter-add,
    row by row: one 4C-wide row instead of four C-wide ones is what makes the pair cheap. Each
    image's samples are gathered from that image's own flat table (a gather batched over N):
    one table of every image would hide from XLA's partitioner that a data-parallel device
    only reads its own images, and the backward scatter-add would then be all-reduced over the
    devices, a whole feature map per step (6.4 MiB at 48x64, batch 4; 100x at 480x640).

    Args:
      images: (N, H, W, G, C).
      rows, cols: (N, H', W', G, K) float pixel coordinates (K samples per output pixel and
        group) into image n, group g.
    Returns:
      corners (N, H', W', G, K, 4, C) and weights (N, H', W', G, K, 4); the sample is
      sum_q weights[..., q] * corners[..., q, :].
    """
    n, h, w, g, c = images.shape
    table = corner_table(images).reshape(n, (h + 1) * (w + 1) * g, 4, c)
    r0 = jnp.floor(rows)
    c0 = jnp.floor(cols)
    fr, fc = rows - r0, cols - c0
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)
    # A cell whose four corners are all outside reads nothing (weight 0, any valid row).
    touches = (r0 >= -1) & (r0 < h) & (c0 >= -1) & (c0 < w)
    group_id = jax.lax.broadcasted_iota(jnp.int32, rows.shape, 3)
    flat = ((r0 + 1) * (w + 1) + (c0 + 1)) * g + group_id  # within the sample's own image
    corners = jax.vmap(lambda t, i: t[i])(table, jnp.where(touches, flat, 0))
    weights = jnp.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], axis=-1)
    return corners, jnp.where(touches[..., None], weights, 0.0)


def weighted_sum(weights: jax.Array, values: jax.Array, axes: int) -> jax.Array:
    """sum over the last `axes` axes of weights (..., *A) times values (..., *A, C) -> (..., C)."""
    lead = weights.shape[: weights.ndim - axes]
    count = 1
    for d in weights.shape[weights.ndim - axes:]:
        count *= d
    return jnp.einsum("...k,...kc->...c", weights.reshape(lead + (count,)),
                      values.reshape(lead + (count, values.shape[-1])))


def bilinear_gather(image: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """Sample one image bilinearly at fractional pixel positions, zero outside (`gather_corners`).

    Args:
      image: (H, W, C).
      rows, cols: any equal shape S, float pixel coordinates.
    Returns:
      (*S, C).
    """
    shape = rows.shape
    flat = (1, rows.size, 1, 1, 1)
    corners, weights = gather_corners(image[None, :, :, None, :], rows.reshape(flat),
                                      cols.reshape(flat))
    return weighted_sum(weights, corners, 1).reshape(shape + (image.shape[-1],))


def _kernel_grid(height: int, width: int, dtype) -> tuple[jax.Array, jax.Array]:
    """Base sampling positions of a 3x3, pad 1 kernel: (H, W, 9) rows and cols, k = 3a + b
    with a the kernel row and b the kernel column."""
    a, b = jnp.meshgrid(jnp.arange(3), jnp.arange(3), indexing="ij")
    rows = jnp.arange(height, dtype=dtype)[:, None, None] - 1 + a.reshape(-1).astype(dtype)
    cols = jnp.arange(width, dtype=dtype)[None, :, None] - 1 + b.reshape(-1).astype(dtype)
    return jnp.broadcast_to(rows, (height, width, 9)), jnp.broadcast_to(cols, (height, width, 9))


def dcnv4_sample(value: jax.Array, offset_mask: jax.Array, groups: int) -> jax.Array:
    """The DCNv4 core (3x3 kernel, stride 1, pad 1, dilation 1, offset scale 1, no softmax).

    Args:
      value: (B, H, W, C) projected values, C = groups * Cg.
      offset_mask: (B, H, W, >= groups * 27): for group g, channels [27g : 27g + 18] are nine
        (dx, dy) pairs and [27g + 18 : 27g + 27] nine modulation scalars; trailing channels
        (the reference pads to a multiple of 8) are ignored.
    Returns:
      (B, H, W, C): per group, sum_k m_k * value_g(h - 1 + j + dy_k, w - 1 + i + dx_k) with
      kernel point k = 3i + j, i over the kernel's width (outer) and j over its height.
    """
    b, h, w, c = value.shape
    cg = c // groups
    om = offset_mask[..., : groups * 27].reshape(b, h, w, groups, 27)
    dx, dy = om[..., 0:18:2], om[..., 1:18:2]          # (B, H, W, G, 9)
    modulation = om[..., 18:27]
    # DCNv4's k = 3i + j (i = column) is the transpose of the row-major grid, k' = 3j + i.
    base_r, base_c = _kernel_grid(h, w, value.dtype)
    base_r = base_r.reshape(h, w, 3, 3).transpose(0, 1, 3, 2).reshape(h, w, 9)
    base_c = base_c.reshape(h, w, 3, 3).transpose(0, 1, 3, 2).reshape(h, w, 9)
    rows = base_r[None, :, :, None, :] + dy                      # (B, H, W, G, 9)
    cols = base_c[None, :, :, None, :] + dx
    # The gathered corners (B, H, W, G, 36, Cg) are 36x the value map (675 MB for the two layers
    # at batch 2, 240x320): recomputed in the backward pass (one more gather) instead of kept.
    @jax.checkpoint
    def sample(value, rows, cols, modulation):
        corners, weights = gather_corners(value.reshape(b, h, w, groups, cg), rows, cols)
        # One weighted sum over the 9 kernel points x 4 corners, in the output's own layout.
        return weighted_sum(modulation[..., None] * weights, corners, 2)   # (B, H, W, G, Cg)

    return sample(value, rows, cols, modulation).reshape(b, h, w, c)


def deformable_propagation(depth: jax.Array, offsets: jax.Array, affinity: jax.Array) -> jax.Array:
    """One DySPN propagation P(h): a modulated deformable 3x3 conv with all-ones weight.

    Args:
      depth: (B, H, W, 1) current depth estimate h, metres.
      offsets: (B, H, W, 18): kernel point k = 3a + b (row-major) has (dy, dx) = channels (2k, 2k+1).
      affinity: (B, H, W, 9) weights of the nine samples.
    Returns:
      (B, H, W, 1): sum_k affinity_k * h(y - 1 + a + dy_k, x - 1 + b + dx_k), zero outside.
    """
    _, h, w, _ = depth.shape
    base_r, base_c = _kernel_grid(h, w, depth.dtype)
    # (dy, dx) pairs by a reshape rather than stride-2 slices: same values, and IREE's llvm-cpu
    # backend materialises a strided slice of the float16-rounded offsets as a whole-image stack
    # buffer (over its 32 KiB limit at any useful size).
    pairs = offsets.reshape(offsets.shape[:-1] + (9, 2))
    rows = base_r[None] + pairs[..., 0]
    cols = base_c[None] + pairs[..., 1]
    corners, weights = gather_corners(depth[:, :, :, None, :], rows[:, :, :, None],
                                      cols[:, :, :, None])      # (B, H, W, 1, 9, 4, 1)
    return weighted_sum(affinity[:, :, :, None, :, None] * weights, corners, 2)[:, :, :, 0]
