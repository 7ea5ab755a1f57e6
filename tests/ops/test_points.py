"""The point encoding: what the data pipeline writes is what the 3D branch reads back."""

import jax.numpy as jnp
import numpy as np

from tofjax.ops.points import POINT_COLUMNS, encode_points, point_pixels, scaled_point_features


def test_encode_matches_a_plain_loop_and_decodes_to_the_pixels():
    rng = np.random.default_rng(0)
    h, w, n = 48, 64, 40
    v, u = rng.integers(0, h, n), rng.integers(0, w, n)
    z = rng.uniform(0.3, 40.0, n)
    rgb = rng.random((n, 3))
    K = (52.0, 51.0, 31.5, 23.0)
    got = encode_points(v, u, z, K, rgb)
    assert got.shape == (n, len(POINT_COLUMNS)) and got.dtype == np.float32
    for i in range(n):
        fx, fy, cx, cy = K
        want = [v[i] - 240.0, u[i] - 320.0, (u[i] - cx) / fx * z[i], (v[i] - cy) / fy * z[i], z[i], *rgb[i]]
        np.testing.assert_allclose(got[i], np.float32(want), rtol=1e-6)
    pixels = np.asarray(point_pixels(jnp.asarray(got[None])))[0]
    np.testing.assert_array_equal(pixels, np.stack([v, u], -1))


def test_scaled_features_divide_only_the_pixel_columns():
    pts = jnp.asarray(np.arange(16, dtype=np.float32).reshape(1, 2, 8) + 1)
    got = np.asarray(scaled_point_features(pts))
    np.testing.assert_allclose(got[..., 0], np.asarray(pts)[..., 0] / 240.0, rtol=1e-6)
    np.testing.assert_allclose(got[..., 1], np.asarray(pts)[..., 1] / 320.0, rtol=1e-6)
    np.testing.assert_array_equal(got[..., 2:], np.asarray(pts)[..., 2:])
