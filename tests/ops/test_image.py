"""tofjax.ops.image (depthwise conv, pools, align-corners resize, reflection pad, ConvTranspose)
against explicit loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.ops.image import (channel_pools, conv3x3_stride2, conv_transpose_3x3_s2,
                              coordinate_pools,
                              depthwise_conv3x3, max_pool2x2, reflection_pad1,
                              resize_bilinear_align_corners, spatial_pools)

# Eager op-by-op dispatch compiles every primitive separately; jitted wrappers are much faster.
_dw = jax.jit(depthwise_conv3x3, static_argnums=2)
_resize = jax.jit(resize_bilinear_align_corners, static_argnums=1)
_convt = jax.jit(conv_transpose_3x3_s2)


def _rand(seed, *shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


# ---------------------------------------------------------------- depthwise conv

def _loop_depthwise(x, kern, d):
    b, h, w, c = x.shape
    out = np.zeros(x.shape, np.float64)
    for bb in range(b):
        for y in range(h):
            for xx in range(w):
                for ch in range(c):
                    acc = 0.0
                    for a in range(3):
                        for e in range(3):
                            r, cc = y - d + a * d, xx - d + e * d
                            if 0 <= r < h and 0 <= cc < w:
                                acc += float(kern[a, e, ch]) * float(x[bb, r, cc, ch])
                    out[bb, y, xx, ch] = acc
    return out


def _lax_depthwise(x, kern, d):
    c = x.shape[-1]
    return jax.lax.conv_general_dilated(
        x, kern.reshape(3, 3, 1, c), window_strides=(1, 1), padding=((d, d), (d, d)),
        rhs_dilation=(d, d), dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=c,
        precision=jax.lax.Precision.HIGHEST)


@pytest.mark.parametrize("dilation", [1, 2, 3])
def test_depthwise_conv3x3_loop_and_lax(dilation):
    x = _rand(60 + dilation, 2, 5, 7, 3)
    kern = _rand(70 + dilation, 3, 3, 3)
    got = np.asarray(_dw(jnp.asarray(x), jnp.asarray(kern), dilation))
    assert got.shape == x.shape
    np.testing.assert_allclose(got, _loop_depthwise(x, kern, dilation), rtol=1e-5, atol=1e-5)
    lax = np.asarray(_lax_depthwise(jnp.asarray(x), jnp.asarray(kern), dilation))
    np.testing.assert_allclose(got, lax, rtol=1e-5, atol=1e-5)


def test_depthwise_conv3x3_gradient_matches_lax():
    x = jnp.asarray(_rand(63, 1, 5, 7, 2))
    kern = jnp.asarray(_rand(64, 3, 3, 2))
    wgt = jnp.asarray(_rand(65, 1, 5, 7, 2))
    for d in (1, 2):
        g = jax.jit(jax.grad(lambda a, k: jnp.sum(depthwise_conv3x3(a, k, d) * wgt), argnums=(0, 1)))(x, kern)
        gl = jax.jit(jax.grad(lambda a, k: jnp.sum(_lax_depthwise(a, k, d) * wgt), argnums=(0, 1)))(x, kern)
        for a, b in zip(g, gl):
            assert np.isfinite(np.asarray(a)).all()
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- max pool

@pytest.mark.parametrize("hw", [(5, 7), (4, 6), (3, 2)])
def test_max_pool2x2_loop(hw):
    h, w = hw
    x = _rand(66, 2, h, w, 3)
    got = np.asarray(max_pool2x2(jnp.asarray(x)))
    assert got.shape == (2, h // 2, w // 2, 3)
    for bb in range(2):
        for y in range(h // 2):
            for xx in range(w // 2):
                for c in range(3):
                    vals = [x[bb, 2 * y + a, 2 * xx + e, c] for a in range(2) for e in range(2)]
                    assert got[bb, y, xx, c] == max(vals)


# ---------------------------------------------------------------- align-corners resize

def _loop_resize(x, h_out, w_out):
    """torch F.interpolate(mode='bilinear', align_corners=True): src = dst * (in-1)/(out-1)
    (0 when out == 1); neighbours floor(src) and min(floor(src)+1, in-1)."""
    b, h_in, w_in, c = x.shape
    sy = (h_in - 1) / (h_out - 1) if h_out > 1 else 0.0
    sx = (w_in - 1) / (w_out - 1) if w_out > 1 else 0.0
    out = np.zeros((b, h_out, w_out, c), np.float64)
    for bb in range(b):
        for y in range(h_out):
            fy = y * sy
            y0 = min(int(math.floor(fy)), h_in - 1)
            y1 = min(y0 + 1, h_in - 1)
            ly = fy - y0
            for xx in range(w_out):
                fx = xx * sx
                x0 = min(int(math.floor(fx)), w_in - 1)
                x1 = min(x0 + 1, w_in - 1)
                lx = fx - x0
                for ch in range(c):
                    top = (1 - lx) * x[bb, y0, x0, ch] + lx * x[bb, y0, x1, ch]
                    bot = (1 - lx) * x[bb, y1, x0, ch] + lx * x[bb, y1, x1, ch]
                    out[bb, y, xx, ch] = (1 - ly) * top + ly * bot
    return out


@pytest.mark.parametrize("src,dst", [((3, 4), (5, 7)), ((5, 7), (3, 4)), ((5, 7), (10, 14)),
                                     ((2, 3), (5, 7)), ((5, 7), (1, 7)), ((5, 7), (5, 1))])
def test_resize_bilinear_align_corners_loop(src, dst):
    x = _rand(67, 2, *src, 3)
    got = np.asarray(_resize(jnp.asarray(x), dst))
    assert got.shape == (2, *dst, 3)
    np.testing.assert_allclose(got, _loop_resize(x, *dst), rtol=1e-5, atol=1e-5)
    # align_corners=True keeps the four corners exactly.
    if dst[0] > 1 and dst[1] > 1:
        for r, c in ((0, 0), (-1, -1), (0, -1), (-1, 0)):
            np.testing.assert_allclose(got[:, r, c], x[:, r, c], rtol=1e-6, atol=1e-6)


def test_resize_identity_same_size():
    x = _rand(68, 1, 5, 7, 2)
    got = np.asarray(resize_bilinear_align_corners(jnp.asarray(x), (5, 7)))
    np.testing.assert_array_equal(got, x)


# ---------------------------------------------------------------- attention pools

def test_channel_spatial_coordinate_pools_loop():
    b, h, w, c = 2, 5, 7, 3
    x = _rand(69, b, h, w, c)
    avg, mx = (np.asarray(a) for a in channel_pools(jnp.asarray(x)))
    sp = np.asarray(spatial_pools(jnp.asarray(x)))
    co = np.asarray(coordinate_pools(jnp.asarray(x)))
    assert avg.shape == mx.shape == (b, 1, 1, c)
    assert sp.shape == (b, h, w, 2)
    assert co.shape == (b, h + w, 1, c)
    for bb in range(b):
        for ch in range(c):
            vals = [float(x[bb, y, xx, ch]) for y in range(h) for xx in range(w)]
            np.testing.assert_allclose(avg[bb, 0, 0, ch], sum(vals) / len(vals), rtol=1e-5, atol=1e-6)
            assert mx[bb, 0, 0, ch] == max(vals)
        for y in range(h):
            for xx in range(w):
                vals = [float(x[bb, y, xx, ch]) for ch in range(c)]
                np.testing.assert_allclose(sp[bb, y, xx, 0], sum(vals) / c, rtol=1e-5, atol=1e-6)  # mean first
                assert sp[bb, y, xx, 1] == max(vals)                                             # then max
        for ch in range(c):
            for y in range(h):  # first H entries: average over W of row y
                ref = sum(float(x[bb, y, xx, ch]) for xx in range(w)) / w
                np.testing.assert_allclose(co[bb, y, 0, ch], ref, rtol=1e-5, atol=1e-6)
            for xx in range(w):  # then W entries: average over H of column x
                ref = sum(float(x[bb, y, xx, ch]) for y in range(h)) / h
                np.testing.assert_allclose(co[bb, h + xx, 0, ch], ref, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- reflection pad

def test_reflection_pad1_loop_and_numpy():
    x = _rand(70, 2, 5, 7, 3)
    got = np.asarray(reflection_pad1(jnp.asarray(x)))
    assert got.shape == (2, 7, 9, 3)
    np.testing.assert_array_equal(got, np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect"))

    def refl(i, n):  # torch ReflectionPad2d: -1 -> 1, n -> n - 2 (edge not repeated)
        return -i if i < 0 else (2 * (n - 1) - i if i >= n else i)

    for y in range(7):
        for xx in range(9):
            np.testing.assert_array_equal(got[:, y, xx], x[:, refl(y - 1, 5), refl(xx - 1, 7)])


# ---------------------------------------------------------------- ConvTranspose2d

def _loop_conv_transpose(x, kern):
    """torch ConvTranspose2d(k3, s2, p1, output_padding 1) from its definition:
    out[2y - 1 + a, 2x - 1 + b] += in[y, x] @ W[a, b]; output size 2H x 2W."""
    b, h, w, cin = x.shape
    cout = kern.shape[-1]
    out = np.zeros((b, 2 * h, 2 * w, cout), np.float64)
    for bb in range(b):
        for y in range(h):
            for xx in range(w):
                for a in range(3):
                    for e in range(3):
                        oy, ox = 2 * y - 1 + a, 2 * xx - 1 + e
                        if 0 <= oy < 2 * h and 0 <= ox < 2 * w:
                            for i in range(cin):
                                for o in range(cout):
                                    out[bb, oy, ox, o] += float(x[bb, y, xx, i]) * float(kern[a, e, i, o])
    return out


@pytest.mark.parametrize("hw", [(5, 7), (1, 1), (2, 3)])
def test_conv_transpose_3x3_s2_loop(hw):
    x = _rand(71, 2, *hw, 3)
    kern = _rand(72, 3, 3, 3, 2)
    got = np.asarray(_convt(jnp.asarray(x), jnp.asarray(kern)))
    assert got.shape == (2, 2 * hw[0], 2 * hw[1], 2)
    np.testing.assert_allclose(got, _loop_conv_transpose(x, kern), rtol=1e-5, atol=1e-5)


def test_conv_transpose_single_tap_positions():
    # One input pixel, one-hot kernel tap (a, b): the output is nonzero only at (2y-1+a, 2x-1+b).
    for a in range(3):
        for e in range(3):
            x = np.zeros((1, 3, 4, 1), np.float32)
            x[0, 1, 2, 0] = 1.0
            kern = np.zeros((3, 3, 1, 1), np.float32)
            kern[a, e, 0, 0] = 1.0
            got = np.asarray(_convt(jnp.asarray(x), jnp.asarray(kern)))[0, :, :, 0]
            expect = np.zeros((6, 8), np.float32)
            expect[2 * 1 - 1 + a, 2 * 2 - 1 + e] = 1.0
            np.testing.assert_allclose(got, expect, atol=1e-6)


def test_conv_transpose_gradients_match_lax_input_dilated_form():
    # The phase decomposition must have the gradients of the direct (input-dilated) form.
    x = jnp.asarray(_rand(73, 2, 5, 6, 3))
    kern = jnp.asarray(_rand(74, 3, 3, 3, 4))

    def direct(x, k):
        return jax.lax.conv_general_dilated(x, k[::-1, ::-1], (1, 1), ((1, 2), (1, 2)),
                                            lhs_dilation=(2, 2),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def loss(f):
        return jax.jit(jax.grad(lambda x, k: jnp.sum(jnp.sin(f(x, k))), argnums=(0, 1)))

    for got, want in zip(loss(conv_transpose_3x3_s2)(x, kern), loss(direct)(x, kern)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- Conv2d(k3, stride 2, pad 1)

def _loop_conv3x3_stride2(x, kern):
    """torch Conv2d(k3, s2, p1) from its definition: out[y, x] = sum in[2y-1+a, 2x-1+b] W[a, b]."""
    b, h, w, cin = x.shape
    cout = kern.shape[-1]
    ho, wo = (h + 1) // 2, (w + 1) // 2
    out = np.zeros((b, ho, wo, cout), np.float64)
    for bb in range(b):
        for y in range(ho):
            for xx in range(wo):
                for a in range(3):
                    for e in range(3):
                        iy, ix = 2 * y - 1 + a, 2 * xx - 1 + e
                        if 0 <= iy < h and 0 <= ix < w:
                            out[bb, y, xx] += x[bb, iy, ix].astype(np.float64) @ kern[a, e]
    return out


@pytest.mark.parametrize("hw", [(6, 8), (5, 7), (1, 1), (2, 3)])
def test_conv3x3_stride2_loop(hw):
    x = _rand(75, 2, *hw, 3)
    kern = _rand(76, 3, 3, 3, 2)
    got = np.asarray(jax.jit(conv3x3_stride2)(jnp.asarray(x), jnp.asarray(kern)))
    np.testing.assert_allclose(got, _loop_conv3x3_stride2(x, kern), rtol=1e-5, atol=1e-5)


def test_conv3x3_stride2_gradients_match_lax_strided_form():
    x = jnp.asarray(_rand(77, 2, 7, 6, 3))
    kern = jnp.asarray(_rand(78, 3, 3, 3, 4))

    def direct(x, k):
        return jax.lax.conv_general_dilated(x, k, (2, 2), ((1, 1), (1, 1)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def grads(f):
        return jax.jit(jax.grad(lambda x, k: jnp.sum(jnp.sin(f(x, k))), argnums=(0, 1)))(x, kern)

    for got, want in zip(grads(conv3x3_stride2), grads(direct)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
