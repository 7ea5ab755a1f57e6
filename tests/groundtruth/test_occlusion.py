import numpy as np
import pytest

from tofjax.groundtruth import (OCCLUSION_FILTERS, apply_occlusion_filter, compare_depth, density,
                                min_filter_occlusion, project_points, windowed_min_filter)


def _sparse_foreground_with_background(step=2):
    """A foreground at 2 m sampled every `step` pixels (gaps between), background at 8 m
    everywhere. Returns the z-buffered projection (H, W) = (20, 20)."""
    d = np.full((20, 20), 8.0, np.float32)
    d[4:16:step, 4:16:step] = 2.0
    return d


def test_background_point_behind_foreground_is_removed():
    d = _sparse_foreground_with_background()
    out, removed = min_filter_occlusion(d, window=3, return_removed=True)
    # Every background pixel inside the foreground's extent is removed, foreground kept.
    assert (out[4:15, 4:15][d[4:15, 4:15] == 2.0] == 2.0).all()
    assert (out[5:14, 5:14] != 8.0).all()
    assert removed[5, 5] and not removed[4, 4]
    # Far from the foreground the background survives.
    assert (out[:2] == 8.0).all() and (out[18:] == 8.0).all()


def test_window_must_cover_the_gaps():
    # Foreground every 4th pixel: a 3x3 window misses it from the middle of a gap, 5x5 does not.
    d = _sparse_foreground_with_background(step=4)
    assert min_filter_occlusion(d, window=3)[6, 6] == 8.0
    assert min_filter_occlusion(d, window=5)[6, 6] == 0.0


def test_threshold_grows_with_depth():
    # A 0.3 m step is noise-level at 20 m (alpha * 20 = 1 m) but a real occlusion at 2 m.
    near = np.array([[2.0, 2.3]], np.float32)
    far = np.array([[20.0, 20.3]], np.float32)
    assert min_filter_occlusion(near, window=3, tau0=0.1, alpha=0.05)[0, 1] == 0.0
    assert min_filter_occlusion(far, window=3, tau0=0.1, alpha=0.05)[0, 1] == pytest.approx(20.3)


def test_empty_pixels_do_not_count_and_window_1_is_identity():
    d = np.zeros((5, 5), np.float32)
    d[2, 2] = 5.0
    assert min_filter_occlusion(d, window=5)[2, 2] == 5.0
    d2 = _sparse_foreground_with_background()
    np.testing.assert_array_equal(min_filter_occlusion(d2, window=1), d2)


def test_projected_cloud_with_hidden_background():
    # A sparse foreground grid at 2 m in front of a dense wall at 6 m: after the filter the
    # wall shows only outside the foreground's footprint.
    K, H, W = (40.0, 40.0, 15.0, 15.0), 31, 31
    g = np.linspace(-0.5, 0.5, 8)
    fg = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    fg = np.concatenate([fg, np.full((len(fg), 1), 2.0)], 1)
    w = np.linspace(-3, 3, 200)
    bg = np.stack(np.meshgrid(w, w), -1).reshape(-1, 2)
    bg = np.concatenate([bg, np.full((len(bg), 1), 6.0)], 1)
    raw = project_points(np.concatenate([fg, bg]), np.eye(4), K, H, W)
    out = min_filter_occlusion(raw, window=5)
    inner = slice(7, 24)  # foreground covers rows/cols ~5..25
    assert ((raw[inner, inner] > 5).sum()) > 100          # the leak the filter must fix
    assert not (out[inner, inner] > 5).any()
    assert (out[0, :] > 5).all()


def _loop_min_reference(d, window, fill_empty):
    """Eq. (1) pixel by pixel: min over the valid (finite, > 0) pixels of the clipped window."""
    h, w = d.shape
    r = window // 2
    out = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            if not fill_empty and not (np.isfinite(d[i, j]) and d[i, j] > 0):
                continue
            vals = [d[a, b] for a in range(max(0, i - r), min(h, i + r + 1))
                    for b in range(max(0, j - r), min(w, j + r + 1)) if np.isfinite(d[a, b]) and d[a, b] > 0]
            if vals:
                out[i, j] = min(vals)
    return out


@pytest.mark.parametrize("window", [1, 3, 5])
@pytest.mark.parametrize("fill_empty", [False, True])
def test_windowed_min_matches_a_loop_reference(window, fill_empty):
    rng = np.random.default_rng(window)
    d = rng.uniform(0.5, 30.0, (13, 17)).astype(np.float32)
    d[rng.random(d.shape) < 0.4] = 0.0                 # holes, as in a projected map
    d[0, 0], d[5, 7], d[12, 16], d[3, 3] = np.nan, np.inf, -1.0, 0.0   # other "no return" values
    np.testing.assert_array_equal(windowed_min_filter(d, window=window, fill_empty=fill_empty),
                                  _loop_min_reference(d, window, fill_empty))


def test_windowed_min_zeros_never_win_and_stay_empty():
    d = np.zeros((5, 5), np.float32)
    d[2, 2], d[2, 3] = 5.0, 7.0
    out = windowed_min_filter(d, window=3)
    assert out[2, 2] == 5.0 and out[2, 3] == 5.0     # the nearer neighbour wins, the zeros do not
    assert (out > 0).sum() == 2                        # no return created where the map had none
    filled = windowed_min_filter(d, window=3, fill_empty=True)
    assert (filled[1:4, 1:4] == 5.0).all() and (filled[1:4, 4] == 7.0).all() and filled[0, 0] == 0.0


def test_windowed_min_paints_the_foreground_over_hidden_background():
    # Unlike "tolerance", which removes the hidden background pixels, "min" gives them the
    # foreground depth; pixels far from the foreground keep their own depth.
    d = _sparse_foreground_with_background()
    out = windowed_min_filter(d, window=3)
    assert (out[3:16, 3:16] == 2.0).all()
    assert (out[:2] == 8.0).all() and (out > 0).all()


def test_apply_occlusion_filter_dispatches_by_name():
    d = _sparse_foreground_with_background()
    assert OCCLUSION_FILTERS == ("tolerance", "min")
    np.testing.assert_array_equal(apply_occlusion_filter(d, "tolerance", window=3, tau0=0.2, alpha=0.0),
                                  min_filter_occlusion(d, window=3, tau0=0.2, alpha=0.0))
    np.testing.assert_array_equal(apply_occlusion_filter(d, "min", window=5),
                                  windowed_min_filter(d, window=5))
    with pytest.raises(ValueError, match=r"^occlusion_filter: unknown filter 'median'; choose from"):
        apply_occlusion_filter(d, "median")
    with pytest.raises(ValueError, match="window"):
        apply_occlusion_filter(d, "min", window=2)


def test_density_counts():
    d = np.zeros((4, 5), np.float32)
    d[0, :3] = 1.0
    d[1, 0] = np.nan
    assert density(d) == pytest.approx(3 / 20)
    region = np.zeros((4, 5), bool)
    region[0] = True
    assert density(d, region) == pytest.approx(3 / 5)
    assert density(np.ones((3, 3))) == 1.0


def test_compare_depth_values():
    ref = np.array([[1.0, 2.0, 0.0, 4.0]], np.float32)
    test = np.array([[1.1, 2.0, 3.0, 0.0]], np.float32)
    s = compare_depth(test, ref)
    assert s["n_common"] == 2
    assert s["rmse"] == pytest.approx(np.sqrt(0.01 / 2), rel=1e-5)
    assert s["rel"] == pytest.approx(0.05, rel=1e-5)
    assert s["max_depth_test"] == pytest.approx(3.0) and s["max_depth_ref"] == pytest.approx(4.0)
    assert s["density_test"] == 0.75 and s["density_ref"] == 0.75
    assert np.isnan(compare_depth(np.zeros((2, 2)), np.ones((2, 2)))["rmse"])


@pytest.mark.parametrize("kw", [dict(window=4), dict(window=0), dict(tau0=-1.0), dict(alpha=np.nan)])
def test_bad_filter_options(kw):
    with pytest.raises(ValueError):
        min_filter_occlusion(np.ones((3, 3)), **kw)


def test_bad_maps():
    with pytest.raises(ValueError, match="depth"):
        min_filter_occlusion(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="depth"):
        windowed_min_filter(np.ones(4))
    with pytest.raises(ValueError, match="shapes differ"):
        compare_depth(np.ones((2, 2)), np.ones((2, 3)))
