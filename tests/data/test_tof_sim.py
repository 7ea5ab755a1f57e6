"""ToF simulator: sensor geometry, reflectivity-limited range, edges, z-buffered reprojection."""

import numpy as np

from tofjax.data.scenes import MAT, Scene
from tofjax.data.synthetic import camera_trajectory, intrinsics_for_size, look_pose, make_scene, render_frame
from tofjax.data.tof_sim import reproject, simulate_tof, tof_from_depth, tof_intrinsics, tof_native


def wall_scene(material: str, distance: float) -> Scene:
    """One big wall facing a camera at the origin looking along +x."""
    return Scene("test", 0, np.array([[distance, -20.0, -20.0]]), np.array([[distance + 1, 20.0, 20.0]]),
                 np.array([MAT[material]], np.int32), np.ones((1, 3), np.float32),
                 np.zeros((2, 3)), False, False)


def test_intrinsics_match_fov():
    fx, fy, cx, cy = tof_intrinsics()
    assert np.isclose(2 * np.degrees(np.arctan(112 / fx)), 56) and np.isclose(2 * np.degrees(np.arctan(86 / fy)), 44)


def test_range_depends_on_reflectivity():
    pose = look_pose(np.zeros(3), 0.0)
    frac = {}
    for mat in ("white_paint", "black_rubber"):
        for d in (1.0, 2.5, 6.0):
            native = tof_native(wall_scene(mat, d), pose, seed=0)
            assert native.shape == (172, 224)
            frac[mat, d] = (native > 0).mean()
            if frac[mat, d] > 0:   # noise grows with distance but stays small
                assert abs(np.median(native[native > 0]) - d) < 0.05 * d
    assert frac["white_paint", 1.0] > 0.9 and frac["white_paint", 2.5] > 0.3
    assert frac["white_paint", 6.0] == 0.0            # beyond any ToF range
    assert frac["black_rubber", 2.5] < 0.05 < frac["white_paint", 2.5]
    # Non-uniform: at the edge of the range the patch frays toward the borders (vignetting).
    n = tof_native(wall_scene("white_paint", 3.0), pose, seed=0) > 0
    assert n[60:112, 80:144].mean() > n[:, :30].mean()


def test_specular_surfaces_return_little():
    pose = look_pose(np.zeros(3), 0.5)   # oblique view: a mirror-like pane sends the light away
    glass = (tof_native(wall_scene("glass", 1.5), pose, seed=1) > 0).mean()
    paint = (tof_native(wall_scene("white_paint", 1.5), pose, seed=1) > 0).mean()
    assert glass < 0.05 < paint


def test_reproject_zbuffer():
    K = np.array([10.0, 10.0, 2.0, 2.0])
    src = np.zeros((5, 5), np.float32)
    src[2, 2], src[2, 3] = 4.0, 2.0
    # Shift the camera so both points land on the same destination pixel: the near one wins.
    T = np.eye(4)
    out = reproject(src, K, T, np.array([1.0, 1.0, 0.0, 0.0]), 3, 3)
    assert out[0, 0] == 2.0 and (out > 0).sum() == 1


def test_simulated_map_is_a_near_sparse_patch():
    tot, near = 0, True
    for kind in ("corridor", "hall"):
        scene = make_scene(kind, 0)
        for pose in camera_trajectory(scene, 3, 0):
            K = intrinsics_for_size(96, 128)
            tof = simulate_tof(scene, pose, K, 96, 128, seed=[0, 1])
            gt = render_frame(scene, pose, K, 96, 128)["depth"]
            v = tof > 0
            tot += v.sum()
            near &= bool((tof[v] < 4.5).all())
            assert v.mean() < 0.5   # large empty regions
            if v.any():   # reprojection error is small where the ToF sees the GT surface
                assert np.median(np.abs(tof[v] - gt[v])) < 0.1
    assert near and tot > 0
    a = simulate_tof(scene, pose, K, 96, 128, seed=[0, 1])
    assert np.array_equal(a, simulate_tof(scene, pose, K, 96, 128, seed=[0, 1]))


def test_tof_from_depth_clips():
    d = np.tile(np.linspace(0.5, 3.0, 640, dtype=np.float32), (48, 1))
    t = tof_from_depth(d, seed=0, max_range=1.5)
    assert t.max() <= 1.5 * 1.02 and (t > 0).sum() > 0.2 * d.size
