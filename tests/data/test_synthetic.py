"""Synthetic scenes: API of docs/CONTRACTS.md, geometry sanity, determinism, speed."""


import numpy as np
import pytest

from tofjax.data.synthetic import (SCENE_KINDS, camera_trajectory, intrinsics_for_size, look_pose,
                                   make_scene, render_frame)


def test_intrinsics_scale():
    np.testing.assert_allclose(intrinsics_for_size(480, 640), [536.2517, 536.3375, 323.6360, 250.8662])
    np.testing.assert_allclose(intrinsics_for_size(240, 320), [268.12585, 268.16875, 161.818, 125.4331])


def test_raycast_single_box():
    scene = make_scene("corridor", 0)
    # A ray straight down from inside the corridor hits the floor at z = 0 with normal +z.
    t, mat, n = scene.raycast(np.array([[2.0, 1.0, 1.4]]), np.array([[0.0, 0.0, -1.0]]))
    assert t.shape == (1,) and mat.dtype == np.int32 and n.shape == (1, 3)
    np.testing.assert_allclose(t, [1.4], atol=1e-4)
    np.testing.assert_allclose(n[0], [0, 0, 1])
    # Rays pointing to the sky of a courtyard miss.
    t, mat, n = make_scene("courtyard", 0).raycast(np.array([[5.0, 5.0, 1.5]]), np.array([[0.0, 0.0, 1.0]]))
    assert np.isinf(t[0]) and mat[0] == -1 and not n.any()


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_render_frame(kind):
    scene = make_scene(kind, 3)
    poses = camera_trajectory(scene, 6, seed=3)
    assert poses.shape == (6, 4, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (6, 3, 3)), atol=1e-9)
    # Smooth: consecutive positions at most ~0.3 m apart.
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() < 0.4
    K = intrinsics_for_size(48, 64)
    fr = render_frame(scene, poses[2], K, 48, 64)
    assert fr["rgb"].shape == (48, 64, 3) and fr["rgb"].dtype == np.uint8
    assert fr["depth"].shape == (48, 64) and fr["depth"].dtype == np.float32
    assert fr["material"].shape == (48, 64) and fr["material"].dtype == np.int32
    d = fr["depth"]
    assert d.min() >= 0 and d.max() <= 40.0
    assert ((fr["material"] >= 0) == (d > 0)).all()
    assert (d > 0).mean() > 0.4 and fr["rgb"].std() > 5   # something textured is in view
    again = render_frame(scene, poses[2], K, 48, 64)
    assert all(np.array_equal(fr[k], again[k]) for k in fr)


def test_depth_is_z_depth():
    # Facing an end wall of a corridor head-on: z-depth is constant over the wall.
    scene = make_scene("corridor", 1)
    pose = look_pose(np.array([scene.box_max[:, 0].max() - 6.0, 1.1, 1.4]), yaw=0.0)
    fr = render_frame(scene, pose, intrinsics_for_size(24, 32), 24, 32)
    centre = fr["depth"][10:14, 14:18]
    assert np.ptp(centre) < 0.6 and centre.min() > 0


def test_scenes_are_large_and_seeded():
    far = []
    for kind in SCENE_KINDS:
        a, b = make_scene(kind, 5), make_scene(kind, 5)
        assert np.array_equal(a.box_min, b.box_min) and np.array_equal(a.box_material, b.box_material)
        assert not np.array_equal(a.box_min, make_scene(kind, 6).box_min)
        ext = a.path.max(0) - a.path.min(0)
        far.append(ext.max())
    assert max(far) > 15   # camera paths span large spaces
    with pytest.raises(ValueError, match="unknown scene kind"):
        make_scene("cave", 0)


def test_render_at_640x480():
    """The full LASER-ToF size renders (its speed is measured by experiments/bench_data.py, not
    here: a timed test fails on a loaded machine)."""
    scene = make_scene("hall", 0)
    pose = camera_trajectory(scene, 2, 0)[0]
    frame = render_frame(scene, pose, intrinsics_for_size(480, 640), 480, 640)
    assert frame["rgb"].shape == (480, 640, 3) and frame["depth"].shape == (480, 640)
    assert (frame["depth"] > 0).mean() > 0.5


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_camera_never_enters_an_obstacle(kind):
    """Long trajectories over several seeds: no camera position lies inside any box (the ray
    caster ignores a box around the camera, which would make the frame see through it)."""
    for seed in range(6):
        scene = make_scene(kind, seed)
        poses = camera_trajectory(scene, 400, seed)
        pos = poses[:, None, :3, 3]
        inside = np.all((pos > scene.box_min[None] + 1e-6) & (pos < scene.box_max[None] - 1e-6), axis=-1)
        assert not inside.any(), (kind, seed, np.argwhere(inside)[:3])
