import numpy as np
import pytest

from tofjax.groundtruth import backproject_depth, density, project_points

K = (50.0, 50.0, 15.0, 11.0)  # 32 x 24 image; the principal point is pixel (11, 15)
H, W = 24, 32


def _look_along(axis_z, position):
    """Camera-to-world pose with the optical axis along `axis_z` (world), y down = world -z."""
    z = np.asarray(axis_z, float) / np.linalg.norm(axis_z)
    y = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, position
    return pose


def test_plane_at_known_distance_gives_exact_depth():
    # A dense fronto-parallel plane 3 m in front of a rotated, translated camera.
    pose = _look_along([1.0, 1.0, 0.0], [2.0, -1.0, 0.5])
    plane_cam = backproject_depth(np.full((H * 4, W * 4), 3.0), (200, 200, 63.5, 47.5))
    world = plane_cam @ pose[:3, :3].T + pose[:3, 3]
    depth = project_points(world, pose, K, H, W)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    assert density(depth) == 1.0
    np.testing.assert_allclose(depth, 3.0, atol=1e-5)


def test_zbuffer_keeps_nearest_and_pixel_rounding():
    pose = np.eye(4)
    # Three points on the same ray through pixel (row 11, col 15) at 4, 2 and 6 m, plus one
    # point that rounds into the next column (u = 15.51) and one behind the camera.
    pts = np.array([[0, 0, 4.0], [0, 0, 2.0], [0, 0, 6.0], [0.51 * 2 / 50, 0, 2.0], [0, 0, -1.0]])
    depth, index = project_points(pts, pose, K, H, W, return_index=True)
    assert depth[11, 15] == pytest.approx(2.0)
    assert index[11, 15] == 1
    assert depth[11, 16] == pytest.approx(2.0)
    assert (depth > 0).sum() == 2
    assert index[0, 0] == -1


def test_backproject_roundtrip():
    rng = np.random.default_rng(0)
    d = rng.uniform(1, 10, (H, W)).astype(np.float32)
    d[rng.random((H, W)) < 0.3] = 0
    pose = _look_along([0.0, 1.0, 0.2], [1.0, 2.0, 3.0])
    back = project_points(backproject_depth(d, K, pose), pose, K, H, W)
    np.testing.assert_allclose(back, d, rtol=1e-5)


@pytest.mark.parametrize(
    "points, pose, size, match",
    [
        (np.array([[0, 0, np.nan]]), np.eye(4), (H, W), "not finite"),
        (np.array([[0, 0, np.inf], [0, 0, 1.0]]), np.eye(4), (H, W), "not finite"),
        (np.zeros((0, 3)), np.eye(4), (H, W), "empty"),
        (np.zeros((5, 2)), np.eye(4), (H, W), r"shape \(M, 3\)"),
        (np.ones((5, 3)), np.diag([2.0, 1, 1, 1]), (H, W), "not a rigid transform"),
        (np.ones((5, 3)), np.diag([-1.0, 1, 1, 1]), (H, W), "not a rigid transform"),
        (np.ones((5, 3)), np.eye(3), (H, W), "4x4"),
        (np.ones((5, 3)), np.eye(4), (0, W), "image size"),
        (np.ones((5, 3)), np.eye(4), (H, 0), "image size"),
    ],
)
def test_bad_input_is_a_clear_error(points, pose, size, match):
    with pytest.raises(ValueError, match=match):
        project_points(points, pose, K, *size)
