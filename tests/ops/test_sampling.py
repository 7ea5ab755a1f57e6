"""tofjax.ops.sampling (bilinear gather, DCNv4 core, DySPN propagation) vs literal loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.ops.sampling import bilinear_gather, dcnv4_sample, deformable_propagation

# Eager op-by-op dispatch compiles every primitive separately; jitted wrappers are much faster.
_bilinear = jax.jit(bilinear_gather)
_dcn = jax.jit(dcnv4_sample, static_argnums=2)
_prop = jax.jit(deformable_propagation)


def _loop_bilinear(img, r, c):
    """Bilinear sample of img (H, W, C) at (r, c); each corner counts only when inside."""
    h, w, ch = img.shape
    r0, c0 = math.floor(r), math.floor(c)
    fr, fc = r - r0, c - c0
    out = np.zeros(ch, np.float64)
    for rr, cc, wgt in ((r0, c0, (1 - fr) * (1 - fc)), (r0, c0 + 1, (1 - fr) * fc),
                        (r0 + 1, c0, fr * (1 - fc)), (r0 + 1, c0 + 1, fr * fc)):
        if 0 <= rr < h and 0 <= cc < w:
            out += wgt * np.asarray(img[rr, cc], np.float64)
    return out


# ---------------------------------------------------------------- bilinear_gather

def test_bilinear_gather_special_points():
    rng = np.random.default_rng(40)
    h, w = 5, 7
    img = rng.normal(size=(h, w, 2)).astype(np.float32)
    pts = [
        ((0.0, 0.0), img[0, 0]), ((4.0, 6.0), img[4, 6]), ((4.0, 0.0), img[4, 0]),
        ((0.0, 6.0), img[0, 6]), ((2.0, 3.0), img[2, 3]),
        ((4.0, 2.5), 0.5 * (img[4, 2] + img[4, 3])),       # on the last row, between columns
        ((-0.5, 2.0), 0.5 * img[0, 2]),                     # half a pixel above
        ((4.5, 2.0), 0.5 * img[4, 2]),                      # half a pixel below
        ((3.0, -0.5), 0.5 * img[3, 0]),                     # half a pixel left
        ((3.0, 6.5), 0.5 * img[3, 6]),                      # half a pixel right
        ((-0.5, -0.5), 0.25 * img[0, 0]),                   # outside corner
        ((4.5, 6.5), 0.25 * img[4, 6]),
        ((-1.0, 3.0), 0.0 * img[0, 0]),                     # exactly one pixel outside
        ((5.0, 3.0), 0.0 * img[0, 0]),
        ((-3.0, 100.0), 0.0 * img[0, 0]),                   # far outside
        ((-50.25, -7.75), 0.0 * img[0, 0]),
        ((-0.25, -0.75), 0.75 * 0.25 * img[0, 0]),          # negative coords inside the fringe
    ]
    rows = jnp.asarray(np.array([p[0][0] for p in pts], np.float32))
    cols = jnp.asarray(np.array([p[0][1] for p in pts], np.float32))
    got = np.asarray(_bilinear(jnp.asarray(img), rows, cols))
    assert got.shape == (len(pts), 2)
    for n, ((r, c), expect) in enumerate(pts):
        np.testing.assert_allclose(got[n], expect, rtol=1e-6, atol=1e-6, err_msg=str((r, c)))
        np.testing.assert_allclose(got[n], _loop_bilinear(img, r, c), rtol=1e-6, atol=1e-6)


def test_bilinear_gather_random_loop_any_shape():
    rng = np.random.default_rng(41)
    h, w = 5, 7
    img = rng.normal(size=(h, w, 3)).astype(np.float32)
    rows = rng.uniform(-2.0, h + 1.0, size=(4, 6)).astype(np.float32)
    cols = rng.uniform(-2.0, w + 1.0, size=(4, 6)).astype(np.float32)
    got = np.asarray(_bilinear(jnp.asarray(img), jnp.asarray(rows), jnp.asarray(cols)))
    assert got.shape == (4, 6, 3)
    for i in range(4):
        for j in range(6):
            np.testing.assert_allclose(got[i, j], _loop_bilinear(img, float(rows[i, j]),
                                                                 float(cols[i, j])),
                                       rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- DCNv4

def _loop_dcnv4(value, om, groups):
    """Spec, literally: group g reads om[g*27 : g*27+18] as nine (dx, dy) pairs and
    om[g*27+18 : g*27+27] as nine modulation scalars; kernel point k = 3i + j, i over the
    kernel's width (outer), j over its height (inner), sampled at row h-1+j+dy_k, col w-1+i+dx_k."""
    b, hh, ww, c = value.shape
    cg = c // groups
    out = np.zeros((b, hh, ww, c), np.float64)
    for bb in range(b):
        for g in range(groups):
            img = value[bb, :, :, g * cg:(g + 1) * cg]
            for y in range(hh):
                for x in range(ww):
                    base = g * 27
                    for i in range(3):
                        for j in range(3):
                            k = 3 * i + j
                            dx = float(om[bb, y, x, base + 2 * k])
                            dy = float(om[bb, y, x, base + 2 * k + 1])
                            m = float(om[bb, y, x, base + 18 + k])
                            s = _loop_bilinear(img, y - 1 + j + dy, x - 1 + i + dx)
                            out[bb, y, x, g * cg:(g + 1) * cg] += m * s
    return out


def _dcn_case(seed, b=1, h=5, w=7, groups=2, cg=3, trailing=4):
    rng = np.random.default_rng(seed)
    value = rng.normal(size=(b, h, w, groups * cg)).astype(np.float32)
    om = rng.normal(size=(b, h, w, groups * 27 + trailing)).astype(np.float32)
    om[..., : groups * 27] *= 1.2  # offsets large enough to leave the map at the borders
    om[..., groups * 27:] = 1e3    # trailing channels must be ignored
    return value, om


def test_dcnv4_sample_matches_literal_loop():
    value, om = _dcn_case(42)
    got = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 2))
    assert got.shape == value.shape
    np.testing.assert_allclose(got, _loop_dcnv4(value, om, 2), rtol=1e-5, atol=1e-5)


def test_dcnv4_sample_batch2_groups1_no_trailing():
    value, om = _dcn_case(43, b=2, h=4, w=3, groups=1, cg=2, trailing=0)
    got = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 1))
    np.testing.assert_allclose(got, _loop_dcnv4(value, om, 1), rtol=1e-5, atol=1e-5)


def test_dcnv4_sample_trailing_channels_ignored():
    value, om = _dcn_case(44)
    om2 = om.copy()
    om2[..., 54:] = -7.0
    a = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 2))
    b = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om2), 2))
    np.testing.assert_array_equal(a, b)


def test_dcnv4_kernel_point_order_single_tap():
    """Only kernel point k has modulation 1 and zero offset: the output is value at
    (h - 1 + j, w - 1 + i) with k = 3i + j (i = column offset), zero outside."""
    rng = np.random.default_rng(45)
    h, w = 5, 7
    value = rng.normal(size=(1, h, w, 4)).astype(np.float32)
    for k in (1, 3, 5, 6):
        i, j = divmod(k, 3)
        om = np.zeros((1, h, w, 56), np.float32)
        om[..., 18 + k] = 1.0        # group 0
        om[..., 27 + 18 + k] = 2.0   # group 1, doubled
        got = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 2))
        for y in range(h):
            for x in range(w):
                r, c = y - 1 + j, x - 1 + i
                expect = value[0, r, c] if (0 <= r < h and 0 <= c < w) else np.zeros(4)
                np.testing.assert_allclose(got[0, y, x, :2], expect[:2], atol=1e-6)
                np.testing.assert_allclose(got[0, y, x, 2:], 2 * expect[2:], atol=1e-6)
    # Offset (dx, dy) = (1, 0) on the centre tap moves one column right.
    om = np.zeros((1, h, w, 56), np.float32)
    om[..., 18 + 4] = 1.0
    om[..., 2 * 4] = 1.0  # dx of k = 4
    got = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 2))
    np.testing.assert_allclose(got[0, :, :-1, :2], value[0, :, 1:, :2], atol=1e-6)
    np.testing.assert_allclose(got[0, :, -1, :2], 0.0, atol=1e-6)


def test_dcnv4_zero_offsets_unit_mask_is_box_filter():
    rng = np.random.default_rng(46)
    value = rng.normal(size=(1, 5, 7, 4)).astype(np.float32)
    om = np.zeros((1, 5, 7, 56), np.float32)
    om[..., 18:27] = 1.0
    om[..., 45:54] = 1.0
    got = np.asarray(_dcn(jnp.asarray(value), jnp.asarray(om), 2))
    padded = np.pad(value[0], ((1, 1), (1, 1), (0, 0)))
    box = sum(padded[a:a + 5, b:b + 7] for a in range(3) for b in range(3))
    np.testing.assert_allclose(got[0], box, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- DySPN propagation

def _loop_propagation(depth, offsets, affinity):
    b, hh, ww, _ = depth.shape
    out = np.zeros((b, hh, ww, 1), np.float64)
    for bb in range(b):
        for y in range(hh):
            for x in range(ww):
                for a in range(3):
                    for c in range(3):
                        k = 3 * a + c  # row-major
                        dy = float(offsets[bb, y, x, 2 * k])
                        dx = float(offsets[bb, y, x, 2 * k + 1])
                        s = _loop_bilinear(depth[bb], y - 1 + a + dy, x - 1 + c + dx)
                        out[bb, y, x, 0] += float(affinity[bb, y, x, k]) * s[0]
    return out


def _prop_case(seed, b=2, h=5, w=7):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 5.0, size=(b, h, w, 1)).astype(np.float32)
    offsets = (1.5 * rng.normal(size=(b, h, w, 18))).astype(np.float32)
    affinity = rng.normal(size=(b, h, w, 9)).astype(np.float32)
    return depth, offsets, affinity


def test_deformable_propagation_loop():
    depth, offsets, affinity = _prop_case(47)
    got = np.asarray(_prop(*map(jnp.asarray, (depth, offsets, affinity))))
    assert got.shape == depth.shape
    np.testing.assert_allclose(got, _loop_propagation(depth, offsets, affinity), rtol=1e-5, atol=1e-5)


def test_deformable_propagation_offset_pair_is_dy_dx():
    rng = np.random.default_rng(48)
    depth = rng.normal(size=(1, 5, 7, 1)).astype(np.float32)
    aff = np.zeros((1, 5, 7, 9), np.float32)
    aff[..., 4] = 1.0
    off = np.zeros((1, 5, 7, 18), np.float32)
    off[..., 8] = 1.0  # dy of the centre tap: one row down
    got = np.asarray(_prop(*map(jnp.asarray, (depth, off, aff))))
    np.testing.assert_allclose(got[0, :-1], depth[0, 1:], atol=1e-6)
    np.testing.assert_allclose(got[0, -1], 0.0, atol=1e-6)
    # Tap k = 1 (a = 0, b = 1) with no offset reads the pixel above.
    aff = np.zeros((1, 5, 7, 9), np.float32)
    aff[..., 1] = 1.0
    got = np.asarray(_prop(jnp.asarray(depth), jnp.zeros((1, 5, 7, 18)),
                                            jnp.asarray(aff)))
    np.testing.assert_allclose(got[0, 1:], depth[0, :-1], atol=1e-6)
    np.testing.assert_allclose(got[0, 0], 0.0, atol=1e-6)


# ---------------------------------------------------------------- gradients

def _finite(tree):
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(tree))


def test_gradients_finite():
    value, om = _dcn_case(49)
    g = jax.jit(jax.grad(lambda v, o: jnp.sum(jnp.tanh(dcnv4_sample(v, o, 2))), argnums=(0, 1)))(
        jnp.asarray(value), jnp.asarray(om))
    assert _finite(g) and np.abs(np.asarray(g[1][..., :54])).sum() > 0
    np.testing.assert_array_equal(np.asarray(g[1][..., 54:]), 0.0)

    depth, offsets, affinity = _prop_case(50)
    g = jax.jit(jax.grad(lambda d, o, a: jnp.sum(deformable_propagation(d, o, a) ** 2), argnums=(0, 1, 2)))(
        *map(jnp.asarray, (depth, offsets, affinity)))
    assert _finite(g) and all(np.abs(np.asarray(x)).sum() > 0 for x in g)

    rng = np.random.default_rng(51)
    img = jnp.asarray(rng.normal(size=(5, 7, 2)).astype(np.float32))
    rows = jnp.asarray(np.array([0.0, 4.0, -0.5, 4.5, -3.0, 2.3, 1.7], np.float32))
    cols = jnp.asarray(np.array([0.0, 6.0, 3.0, -0.5, 9.0, 6.9, 0.1], np.float32))
    g = jax.jit(jax.grad(lambda im, r, c: jnp.sum(bilinear_gather(im, r, c) ** 2), argnums=(0, 1, 2)))(
        img, rows, cols)
    assert _finite(g)


def test_bilinear_gather_image_gradient_is_corner_weights():
    rng = np.random.default_rng(52)
    img = rng.normal(size=(5, 7, 1)).astype(np.float32)
    r, c = -0.25, 5.5  # top corners outside, bottom-left/right inside
    g = np.asarray(jax.jit(jax.grad(
        lambda im: bilinear_gather(im, jnp.float32(r), jnp.float32(c))[0]))(jnp.asarray(img)))
    expect = np.zeros((5, 7, 1))
    expect[0, 5, 0] = 0.75 * 0.5
    expect[0, 6, 0] = 0.75 * 0.5
    np.testing.assert_allclose(g, expect, atol=1e-7)


def _away_from_integers(x, margin=1e-3):
    frac = x - np.floor(x)
    return np.where(frac < margin, x + 2 * margin, np.where(frac > 1 - margin, x - 2 * margin, x))


def test_directional_derivative_matches_finite_difference_float64():
    rng = np.random.default_rng(53)
    with jax.enable_x64(True):
        # bilinear_gather: derivative along a random direction in (image, rows, cols).
        img = rng.normal(size=(5, 7, 2))
        rows = _away_from_integers(rng.uniform(-1.5, 5.5, size=12))
        cols = _away_from_integers(rng.uniform(-1.5, 7.5, size=12))
        primal = tuple(jnp.asarray(a, jnp.float64) for a in (img, rows, cols))
        tangent = tuple(jnp.asarray(rng.normal(size=a.shape), jnp.float64) for a in (img, rows, cols))
        assert primal[0].dtype == jnp.float64

        @jax.jit
        def f(im, r, c):
            return jnp.sum(jnp.sin(bilinear_gather(im, r, c)))

        _, jvp = jax.jit(lambda x, t: jax.jvp(f, x, t))(primal, tangent)
        eps = 1e-6
        plus = f(*(p + eps * t for p, t in zip(primal, tangent)))
        minus = f(*(p - eps * t for p, t in zip(primal, tangent)))
        np.testing.assert_allclose(float(jvp), float((plus - minus) / (2 * eps)), rtol=1e-6, atol=1e-8)

        # deformable_propagation: along (depth, offsets, affinity).
        depth = rng.uniform(0.5, 5.0, size=(1, 5, 7, 1))
        offsets = rng.normal(size=(1, 5, 7, 18))
        # keep sample positions (integer base + offset) away from pixel boundaries
        offsets = _away_from_integers(offsets)
        affinity = rng.normal(size=(1, 5, 7, 9))
        primal = tuple(jnp.asarray(a, jnp.float64) for a in (depth, offsets, affinity))
        tangent = tuple(jnp.asarray(rng.normal(size=a.shape), jnp.float64) for a in primal)

        @jax.jit
        def p(d, o, a):
            return jnp.sum(deformable_propagation(d, o, a) ** 2)

        val, jvp = jax.jit(lambda x, t: jax.jvp(p, x, t))(primal, tangent)
        assert val.dtype == jnp.float64
        plus = p(*(x + eps * t for x, t in zip(primal, tangent)))
        minus = p(*(x - eps * t for x, t in zip(primal, tangent)))
        np.testing.assert_allclose(float(jvp), float((plus - minus) / (2 * eps)), rtol=1e-6, atol=1e-8)
    # The x64 context does not leak.
    assert jnp.zeros(1).dtype == jnp.float32
