"""Moving features between points and pixels: gather at pixels, JPP segment-sum pooling."""

from __future__ import annotations

import jax
import jax.numpy as jnp

def gather_at_pixels(image: jax.Array, pixels: jax.Array) -> jax.Array:
    """Read an image at integer pixels: (B, H, W, C), (B, N, 2) (row, col) -> (B, N, C).

    Out-of-range pixels (a padded point) are clamped to the border; callers mask them.
    """
    _, h, w, _ = image.shape
    rows = jnp.clip(pixels[..., 0], 0, h - 1)
    cols = jnp.clip(pixels[..., 1], 0, w - 1)
    return jax.vmap(lambda im, r, c: im[r, c])(image, rows, cols)


def jpp_pool(descriptors: jax.Array, pixels: jax.Array, mask: jax.Array | None,
             grid_hw: tuple[int, int], stride: int = 2) -> jax.Array:
    """JPP pooling: sum per-point descriptors into the pixel-grid cell each point falls in.

    Args:
      descriptors: (B, N, C) per-point descriptors.
      pixels: (B, N, 2) int (row, col) at full resolution.
      mask: (B, N) bool, False points (padding) are ignored; None = all valid.
      grid_hw: (h, w) of the output grid, normally (H/stride, W/stride).
      stride: pixels per grid cell; a point lands in cell (row // stride, col // stride).
    Returns:
      (B, h, w, C): the sum of the descriptors of the points in each cell (0 where none).
      Points outside the grid are dropped.
    """
    b, n, c = descriptors.shape
    h, w = grid_hw
    rows, cols = pixels[..., 0] // stride, pixels[..., 1] // stride
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    if mask is not None:
        inside = inside & mask.astype(bool)
    # Dropped points go to an extra segment per batch element that is sliced off. One
    # segment-sum over the flattened batch instead of a vmap: the same sums, and a scatter
    # without batching dimensions, which ONNX converters (jax2onnx) can express as ScatterND.
    cells = h * w + 1
    segment = jnp.where(inside, rows * w + cols, h * w) + jnp.arange(b)[:, None] * cells
    pooled = jax.ops.segment_sum(descriptors.reshape(b * n, c), segment.reshape(b * n),
                                 num_segments=b * cells)
    return pooled.reshape(b, cells, c)[:, : h * w].reshape(b, h, w, c)
