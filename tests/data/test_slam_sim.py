"""Visual-SLAM points: detectors, cap, depth-squared noise, outliers, ToF&Visual combination."""

import functools

import numpy as np
import pytest

from tofjax.data.slam_sim import SlamConfig, combine_tof_visual, detect_keypoints, simulate_visual_points


@functools.lru_cache
def checker(h=96, w=128):
    """A rendered synthetic frame: textured like the data the detectors run on."""
    from tofjax.data.synthetic import camera_trajectory, intrinsics_for_size, make_scene, render_frame
    scene = make_scene("hall", 2)
    return render_frame(scene, camera_trajectory(scene, 2, 2)[0], intrinsics_for_size(h, w), h, w)["rgb"]


@pytest.mark.parametrize("det", ["orb", "fast", "gftt"])
def test_detectors_and_cap(det):
    cfg = SlamConfig(detector=det, max_points=4000)
    vu = detect_keypoints(checker(), cfg)
    cap = round(4000 * 96 * 128 / (640 * 480))
    assert 10 < len(vu) <= cap and vu.dtype == np.int64
    assert np.array_equal(vu, detect_keypoints(checker(), cfg))


def test_unknown_detector():
    with pytest.raises(ValueError, match="detector"):
        detect_keypoints(checker(), SlamConfig(detector="sift2"))


def test_noise_grows_with_depth_squared_and_outliers():
    cfg = SlamConfig(detector="fast", max_points=100000, outlier_fraction=0.0)
    errs = {}
    for z in (2.0, 20.0):
        gt = np.full((96, 128), z, np.float32)
        vis = simulate_visual_points(checker(), gt, seed=0, cfg=cfg)
        errs[z] = np.std(vis[vis > 0] - z)
    ratio = errs[20.0] / errs[2.0]
    assert 50 < ratio < 200   # ~100 = (20/2)^2 (clipping aside)
    gt = np.full((96, 128), 5.0, np.float32)
    vis = simulate_visual_points(checker(), gt, 0, SlamConfig(detector="fast", max_points=100000,
                                                              outlier_fraction=0.2, sigma_coeff=0.0))
    bad = np.abs(vis[vis > 0] - 5.0) > 0.01
    assert 0.1 < bad.mean() < 0.3


def test_no_points_where_gt_missing_and_combine():
    gt = np.zeros((96, 128), np.float32)
    gt[:, 64:] = 30.0
    vis = simulate_visual_points(checker(), gt, seed=1)
    assert (vis[:, :64] == 0).all() and (vis > 0).any() and vis.max() <= 40.0
    tof = np.zeros_like(gt)
    tof[:10, :10] = 1.0
    comb = combine_tof_visual(tof, vis)
    assert (comb[:10, :10] == 1.0).all() and np.array_equal(comb[:, 64:], np.where(tof > 0, tof, vis)[:, 64:])
