"""Bilinear sampling with zero outside, DCNv4-style grouped deformable convolution and the
modulated deformable propagation of DySPN.

Coordinates are in pixels with pixel centres at integers (row 0 is the first row's centre),
the convention of both CUDA kernels the reference uses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def bilinear_gather(image: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """Sample one image bilinearly at fractional pixel positions, zero outside.

    Each of the four corners contributes only when it lies inside the image (the rule of
    torchvision's deform_conv2d and of DCNv4), so a sample half a pixel past the border gets
    half the border value.

    Args:
      image: (H, W, C).
      rows, cols: any equal shape S, float pixel coordinates.
    Returns:
      (*S, C).
    """
    h, w, c = image.shape
    flat = image.reshape(h * w, c)
    r0 = jnp.floor(rows)
    c0 = jnp.floor(cols)
    fr, fc = rows - r0, cols - c0
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)
    out = jnp.zeros(rows.shape + (c,), image.dtype)
    for dr, dc, weight in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc),
                           (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        r, cc = r0 + dr, c0 + dc
        inside = (r >= 0) & (r < h) & (cc >= 0) & (cc < w)
        idx = jnp.where(inside, r * w + cc, 0)
        out = out + jnp.where(inside, weight, 0.0)[..., None] * flat[idx]
    return out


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
    rows = base_r[None, :, :, None, :] + dy
    cols = base_c[None, :, :, None, :] + dx
    value_g = value.reshape(b, h, w, groups, cg).transpose(0, 3, 1, 2, 4)  # (B, G, H, W, Cg)
    rows, cols = rows.transpose(0, 3, 1, 2, 4), cols.transpose(0, 3, 1, 2, 4)  # (B, G, H, W, 9)
    sampled = jax.vmap(jax.vmap(bilinear_gather))(value_g, rows, cols)  # (B, G, H, W, 9, Cg)
    out = jnp.einsum("bghwkc,bghwk->bhwgc", sampled, modulation.transpose(0, 3, 1, 2, 4))
    return out.reshape(b, h, w, c)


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
    sampled = jax.vmap(bilinear_gather)(depth, rows, cols)[..., 0]  # (B, H, W, 9)
    return jnp.sum(sampled * affinity, axis=-1, keepdims=True)
