"""The reference's point encoding: the one definition the data pipeline writes and the 3D branch
reads.

A sparse-depth pixel (row v, column u, depth z) becomes the 8 features POINT_COLUMNS:
`[v - 240, u - 320, x, y, z, r, g, b]`, with the constants 240 / 320 at every resolution (the
reference's, from 480x640; the pixel is recovered as floor(f + 240), floor(f + 320)), xyz the
back-projection with the intrinsics (metres, camera frame) and rgb in [0, 1] at that pixel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

POINT_COLUMNS = ("v - 240", "u - 320", "x", "y", "z", "r", "g", "b")
ROW_OFFSET, COL_OFFSET = 240.0, 320.0


def encode_points(v, u, z, K, rgb) -> np.ndarray:
    """Pixels -> points (..., 8) float32 in POINT_COLUMNS order.

    v, u (...) rows and columns (pixels), z (...) depth (metres), K (4,) fx, fy, cx, cy
    (pixels), rgb (..., 3) colour in [0, 1] at each pixel.
    """
    fx, fy, cx, cy = (np.float64(k) for k in K)
    v, u, z = (np.asarray(a, np.float64) for a in (v, u, z))
    xyz = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    return np.concatenate([np.stack([v - ROW_OFFSET, u - COL_OFFSET], -1), xyz,
                           np.asarray(rgb, np.float64)], -1).astype(np.float32)


def point_pixels(points: jax.Array) -> jax.Array:
    """(B, N, >=2) encoded points -> (B, N, 2) int32 pixel (row v, column u):
    `floor(p[0] + 240), floor(p[1] + 320)`, as the reference does at any resolution."""
    rows = jnp.floor(points[..., 0] + ROW_OFFSET)
    cols = jnp.floor(points[..., 1] + COL_OFFSET)
    return jnp.stack([rows, cols], axis=-1).astype(jnp.int32)


def scaled_point_features(points: jax.Array) -> jax.Array:
    """(B, N, 8) -> the pixel columns divided by 240 and 320 (metres and pixels then weigh alike
    in the kNN distances); the other columns as they are."""
    scale = jnp.array([1 / ROW_OFFSET, 1 / COL_OFFSET] + [1.0] * (len(POINT_COLUMNS) - 2), points.dtype)
    return points * scale
