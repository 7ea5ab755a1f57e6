import numpy as np
import pytest

from tofjax.groundtruth import (LivoxPattern, accumulate_map, density, drift_poses, exact_depth,
                                project_points, scan_directions, simulate_scans, voxel_downsample)

from .analytic import PlanesScene, wall

K, H, W = (40.0, 40.0, 19.5, 14.5), 30, 40


def test_pattern_stays_in_fov_and_does_not_repeat():
    pat = LivoxPattern(points_per_second=10_000)
    d, t = scan_directions(0.0, 20_000, pat)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    ax = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    ay = np.degrees(np.arctan2(d[:, 1], d[:, 2]))
    assert np.abs(ax).max() <= 35.2 + 1e-6 and np.abs(ay).max() <= 38.6 + 1e-6
    assert np.abs(ax).max() > 30 and np.abs(ay).max() > 33   # fills the field of view
    assert t[1] - t[0] == pytest.approx(1e-4)
    # Non-repetitive: the second second of scanning does not retrace the first.
    d2, _ = scan_directions(1.0, 1000, pat)
    assert np.abs(d2 - d[:1000]).max() > 0.05


def test_coverage_grows_with_integration_time():
    scene = wall(5.0)
    pat = LivoxPattern(points_per_second=20_000)
    dens = []
    for frames in (1, 5, 20):
        fr = simulate_scans(scene, np.tile(np.eye(4), (frames, 1, 1)), pattern=pat, range_noise=0)
        dens.append(density(project_points(accumulate_map(fr), np.eye(4), K, H, W)))
    assert dens[0] < dens[1] < dens[2]


def test_scan_of_a_plane_has_the_range_noise():
    fr = simulate_scans(wall(5.0), np.eye(4)[None], pattern=LivoxPattern(points_per_second=50_000),
                        range_noise=0.02, seed=3)
    pts = fr[0].points
    ranges = np.linalg.norm(pts, axis=1)
    exact = 5.0 * ranges / pts[:, 2]   # to first order the noise is along the beam
    assert abs(np.std(ranges - exact) - 0.02) < 0.003
    assert len(pts) == 5000


def test_min_and_max_range_and_misses():
    scene = PlanesScene([(0.5, -1, 1, -1, 1), (50.0, -1, 1, -1, 1)])  # too near, narrow far plane
    fr = simulate_scans(scene, np.eye(4)[None], pattern=LivoxPattern(points_per_second=1000),
                        range_noise=0, min_range=1.0, max_range=40.0)
    assert len(fr[0].points) == 0


def test_drift_poses():
    still = np.tile(np.eye(4), (5, 1, 1))
    np.testing.assert_allclose(drift_poses(still, translation_per_m=0.1, rotation_deg_per_m=1), still)
    moving = np.tile(np.eye(4), (11, 1, 1))
    moving[:, 0, 3] = np.arange(11.0)
    est = drift_poses(moving, translation_per_m=0.05, rotation_deg_per_m=0.5, seed=1)
    np.testing.assert_allclose(est[0], moving[0])
    err = np.linalg.norm(est[:, :3, 3] - moving[:, :3, 3], axis=1)
    assert 0 < err[-1] < 1.0
    for p in est:
        np.testing.assert_allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-9)


def test_voxel_downsample_and_exact_depth():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [1.0, 1.0, 1.0]])
    out = voxel_downsample(pts, 0.1)
    assert len(out) == 2 and np.allclose(np.sort(out[:, 0]), [0.02, 1.0])
    ex = exact_depth(wall(3.0), np.eye(4), K, H, W)
    np.testing.assert_allclose(ex, 3.0, rtol=1e-6)
