"""tofjax.ops.scatter (point pixels, gather at pixels, JPP pooling) against explicit loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.ops.points import point_pixels
from tofjax.ops.scatter import gather_at_pixels, jpp_pool


def test_point_pixels_floor_with_reference_offsets():
    rng = np.random.default_rng(20)
    # Values exactly representable in float32 (multiples of 1/8), many negative, some integer,
    # including the padded point (0, 0) -> pixel (240, 320) and points left/above the image.
    v = rng.integers(-250, 250, size=(2, 30)) + rng.integers(0, 8, size=(2, 30)) / 8.0
    u = rng.integers(-330, 330, size=(2, 30)) + rng.integers(0, 8, size=(2, 30)) / 8.0
    v[0, :4] = [0.0, -240.0, -240.125, 239.875]
    u[0, :4] = [0.0, -320.0, -320.5, -0.125]
    extra = rng.normal(size=(2, 30, 6))
    pts = np.concatenate([v[..., None], u[..., None], extra], axis=-1).astype(np.float32)
    got = np.asarray(point_pixels(jnp.asarray(pts)))
    assert got.shape == (2, 30, 2) and got.dtype == np.int32
    for bb in range(2):
        for n in range(30):
            assert got[bb, n, 0] == math.floor(float(pts[bb, n, 0]) + 240.0), (bb, n)
            assert got[bb, n, 1] == math.floor(float(pts[bb, n, 1]) + 320.0), (bb, n)
    np.testing.assert_array_equal(got[0, :4], [[240, 320], [0, 0], [-1, -1], [479, 319]])


def test_gather_at_pixels_loop_with_clamp():
    rng = np.random.default_rng(21)
    img = rng.normal(size=(2, 5, 7, 3)).astype(np.float32)
    pix = np.stack([rng.integers(-3, 9, size=(2, 25)), rng.integers(-3, 11, size=(2, 25))],
                   axis=-1).astype(np.int32)
    got = np.asarray(gather_at_pixels(jnp.asarray(img), jnp.asarray(pix)))
    assert got.shape == (2, 25, 3)
    for bb in range(2):
        for n in range(25):
            r, c = pix[bb, n]
            if 0 <= r < 5 and 0 <= c < 7:
                np.testing.assert_array_equal(got[bb, n], img[bb, r, c])
            else:  # documented: clamped to the border
                np.testing.assert_array_equal(got[bb, n], img[bb, min(max(r, 0), 4), min(max(c, 0), 6)])


def _loop_jpp(desc, pix, mask, h, w, stride):
    b, n, c = desc.shape
    out = np.zeros((b, h, w, c), np.float64)
    for bb in range(b):
        for p in range(n):
            if mask is not None and not mask[bb, p]:
                continue
            r, cc = int(pix[bb, p, 0]) // stride, int(pix[bb, p, 1]) // stride
            if 0 <= r < h and 0 <= cc < w:
                for ch in range(c):
                    out[bb, r, cc, ch] += desc[bb, p, ch]
    return out


def _jpp_case(seed):
    rng = np.random.default_rng(seed)
    b, n, c, h, w = 2, 48, 3, 5, 7  # grid 5x7 at stride 2 -> full resolution 10x14
    desc = rng.normal(size=(b, n, c)).astype(np.float32)
    rows = rng.integers(-3, 13, size=(b, n))
    cols = rng.integers(-3, 17, size=(b, n))
    # Duplicates: several points in the same pixel and in the same cell via different pixels.
    rows[:, :6] = [4, 4, 5, 5, 4, 9]
    cols[:, :6] = [6, 6, 7, 6, 7, 13]
    # Out of grid on each side, including -1 (floor division keeps it negative).
    rows[:, 6:10] = [-1, 10, 3, 3]
    cols[:, 6:10] = [3, 3, -1, 14]
    pix = np.stack([rows, cols], axis=-1).astype(np.int32)
    mask = rng.random((b, n)) < 0.7
    mask[:, :4] = True
    mask[:, 4] = False  # masked point inside a valid cell that also holds valid points
    mask[:, 6:10] = True
    return desc, pix, mask, (h, w)


def test_jpp_pool_loop():
    desc, pix, mask, (h, w) = _jpp_case(22)
    got = np.asarray(jpp_pool(jnp.asarray(desc), jnp.asarray(pix), jnp.asarray(mask), (h, w), 2))
    ref = _loop_jpp(desc, pix, mask, h, w, 2)
    assert got.shape == (2, h, w, 3)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)
    # Cell (2, 3) holds points 0..3 (valid, pixels (4,6),(4,6),(5,7),(5,6)) and point 4
    # (masked), plus whichever random points also fall there: an explicit duplicate sum.
    for bb in range(2):
        in_cell = [p for p in range(48) if mask[bb, p] and pix[bb, p, 0] // 2 == 2
                   and pix[bb, p, 1] // 2 == 3]
        assert {0, 1, 2, 3} <= set(in_cell) and 4 not in in_cell
        np.testing.assert_allclose(got[bb, 2, 3], desc[bb, in_cell].sum(axis=0), atol=1e-5)
    # Out-of-grid points 6..9 are dropped: perturbing them changes nothing.
    desc2 = desc.copy()
    desc2[:, 6:10] += 100.0
    got2 = np.asarray(jpp_pool(jnp.asarray(desc2), jnp.asarray(pix), jnp.asarray(mask), (h, w), 2))
    np.testing.assert_array_equal(got2, got)


def test_jpp_pool_no_mask_and_stride1():
    desc, pix, _, (h, w) = _jpp_case(23)
    got = np.asarray(jpp_pool(jnp.asarray(desc), jnp.asarray(pix), None, (h, w), 2))
    np.testing.assert_allclose(got, _loop_jpp(desc, pix, None, h, w, 2), rtol=1e-6, atol=1e-6)
    got1 = np.asarray(jax.jit(jpp_pool, static_argnums=(3, 4))(
        jnp.asarray(desc), jnp.asarray(pix), None, (10, 14), 1))
    np.testing.assert_allclose(got1, _loop_jpp(desc, pix, None, 10, 14, 1), rtol=1e-6, atol=1e-6)


def test_jpp_pool_gradient_is_cell_weight():
    desc, pix, mask, (h, w) = _jpp_case(24)
    rng = np.random.default_rng(25)
    wgt = rng.normal(size=(2, h, w, 3)).astype(np.float32)

    def loss(d):
        return jnp.sum(jpp_pool(d, jnp.asarray(pix), jnp.asarray(mask), (h, w), 2) * wgt)

    g = np.asarray(jax.grad(loss)(jnp.asarray(desc)))
    assert np.isfinite(g).all()
    for bb in range(2):
        for p in range(desc.shape[1]):
            r, c = pix[bb, p] // 2
            if mask[bb, p] and 0 <= r < h and 0 <= c < w:
                np.testing.assert_allclose(g[bb, p], wgt[bb, r, c], rtol=1e-6)
            else:
                np.testing.assert_array_equal(g[bb, p], 0.0)
