import numpy as np
import pytest

from tofjax.groundtruth import auto_window, compare_depth, gt_from_map, simulated_gt

from .analytic import PlanesScene, wall

K, H, W = (40.0, 40.0, 19.5, 14.5), 30, 40


def test_simulated_gt_of_a_wall_is_its_distance():
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 0, 3] = 0.2
    gt = simulated_gt(wall(4.0), poses, K, H, W, seed=0, points_per_second=20_000, range_noise=0.0)
    assert gt.shape == (2, H, W) and gt.dtype == np.float32
    assert (gt > 0).mean() > 0.5
    np.testing.assert_allclose(gt[gt > 0], 4.0, atol=1e-4)


def test_simulated_gt_hides_the_wall_behind_a_panel():
    # A panel at 2 m covering the image centre, a wall at 6 m: the centre must read 2 m only,
    # although the scans from the second, shifted pose see wall behind the panel's edge.
    scene = PlanesScene([(2.0, -0.5, 0.5, -0.4, 0.4), (6.0, -50, 50, -50, 50)])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, 0, 3], poses[2, 0, 3] = 0.5, -0.5
    # A sparse map (5k points/s, one 0.1 s scan per pose) leaves gaps in the panel.
    kw = dict(seed=0, points_per_second=5_000, scans_per_pose=1, range_noise=0.0)
    raw = simulated_gt(scene, poses, K, H, W, window=1, **kw)
    panel = (slice(8, 22), slice(11, 29))   # inside the panel: rows 7..22, cols 10..29
    assert (raw[0][panel] > 5).sum() > 0            # leaks without the filter
    for name in ("tolerance", "min"):
        gt = simulated_gt(scene, poses, K, H, W, occlusion_filter=name, **kw)
        assert np.allclose(gt[0][panel][gt[0][panel] > 0], 2.0, atol=1e-4), name
        assert np.isclose(gt[0], 6.0, atol=1e-3).sum() > 50, name
        if name == "min":   # the leaks take the panel's depth instead of being removed
            np.testing.assert_array_equal(gt > 0, raw > 0)


def test_simulated_gt_on_a_synthetic_scene():
    from tofjax.data.synthetic import camera_trajectory, intrinsics_for_size, make_scene, render_frame

    scene = make_scene("corridor", 0)
    poses = camera_trajectory(scene, 3, 0)
    Ks = intrinsics_for_size(24, 32)
    gt = simulated_gt(scene, poses, Ks, 24, 32, seed=1, points_per_second=20_000)
    exact = render_frame(scene, poses[0], Ks, 24, 32)["depth"]
    s = compare_depth(gt[0], exact)
    assert s["density_test"] > 0.4 and s["rel"] < 0.05


def test_options_and_bad_input():
    with pytest.raises(ValueError, match="unknown options"):
        simulated_gt(wall(), np.eye(4)[None], K, H, W, 0, windw=3)
    with pytest.raises(ValueError, match="occlusion_filter: unknown filter 'mni'"):
        simulated_gt(wall(), np.eye(4)[None], K, H, W, 0, occlusion_filter="mni")
    with pytest.raises(ValueError, match="occlusion_filter: unknown filter"):
        gt_from_map(np.ones((3, 3)), np.eye(4), K, H, W, occlusion_filter="")
    with pytest.raises(ValueError, match="image size"):
        simulated_gt(wall(), np.eye(4)[None], K, 0, W, 0)
    with pytest.raises(ValueError, match="no points"):
        simulated_gt(PlanesScene([]), np.eye(4)[None], K, H, W, 0, points_per_second=1000)
    with pytest.raises(ValueError, match="poses\\[1\\]: not a rigid"):
        gt_from_map(np.ones((3, 3)), np.stack([np.eye(4), np.diag([2.0, 1, 1, 1])]), K, H, W)


def test_auto_window_grows_with_resolution():
    assert [auto_window(w) for w in (40, 160, 320, 640)] == [3, 3, 5, 7]
