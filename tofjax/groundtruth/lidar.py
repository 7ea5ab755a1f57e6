"""A Livox-Avia-like LiDAR on the synthetic scenes: scan pattern, scans along poses, a map.

Scan pattern. Livox sensors steer their beams with a pair of rotating (Risley) prisms, which
traces a rosette that never repeats, so coverage of the field of view grows with integration
time (the property the paper's static accumulation relies on). Here, in small-angle form, the
beam's angular offset from the optical axis is the sum of two rotating vectors

    a(t) = r1 [cos w1 t, sin w1 t] + r2 [cos(w2 t + phi_b), sin(w2 t + phi_b)],  r1 + r2 = 1

with w1 / w2 irrational and of opposite sign (a rosette through the centre), scaled to half
the field of view per axis (70.4 deg horizontal x 77.2 deg vertical for the Avia) and mapped to
a ray direction (tan ax, tan ay, 1). Several beams (the Avia has 6) are the same pattern with
phase offsets phi_b. Only the pattern's character (non-repetitive, centre-weighted, filling in
over ~1 s) is modelled, not Livox's exact trajectory.

Frames. The sensor uses OpenCV-like axes (z forward, x right, y down); `lidar_to_camera`
(4x4) places it on the rig, identity by default (sensor at the camera centre). A scan frame
lasts `frame_seconds`; within a frame the sensor is at that frame's pose (as after ideal
motion compensation). Returns are kept for ranges in [min_range, max_range] with Gaussian
range noise along the beam; misses (sky) give no return.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tofjax.errors import ConfigError, InputError

from .projection import (
    as_intrinsics,
    check_pose,
    check_size,
    invert_pose,
    transform_points,
)

__all__ = [
    "LivoxPattern",
    "scan_directions",
    "ScanFrame",
    "simulate_scans",
    "drift_poses",
    "accumulate_map",
    "voxel_downsample",
    "exact_depth",
]


@dataclasses.dataclass(frozen=True)
class LivoxPattern:
    """Scan-pattern parameters (defaults: Livox-Avia-like, non-repetitive mode)."""

    fov_h_deg: float = 70.4          # horizontal field of view (x), degrees
    fov_v_deg: float = 77.2          # vertical field of view (y), degrees
    points_per_second: float = 240_000.0  # Avia: 240k points/s (first return)
    beams: int = 6
    f1_hz: float = 17.0              # prism 1 rotation
    f2_hz: float = -17.0 / 1.61803398875  # prism 2, golden-ratio speed ratio: never repeats
    r1: float = 0.5                  # share of the deflection from prism 1 (r2 = 1 - r1)


def scan_directions(start_time: float, n: int, pattern: LivoxPattern = LivoxPattern()):
    """Unit beam directions of points `start_time + k / pps`, k = 0..n-1, in the sensor frame.

    Returns (dirs (n, 3) float64 unit vectors, times (n,) float64 seconds).
    """
    if pattern.points_per_second <= 0 or pattern.beams < 1:
        raise ConfigError("pattern: points_per_second must be > 0 and beams >= 1")
    k = np.arange(int(n), dtype=np.float64)
    times = start_time + k / pattern.points_per_second
    # Beams fire round-robin; each beam sweeps the same rosette with its own phase.
    beam = (k % pattern.beams).astype(np.float64)
    phase = 2.0 * np.pi * beam / pattern.beams
    w1, w2 = 2 * np.pi * pattern.f1_hz, 2 * np.pi * pattern.f2_hz
    r1, r2 = pattern.r1, 1.0 - pattern.r1
    ax = r1 * np.cos(w1 * times + phase) + r2 * np.cos(w2 * times + 2 * phase)
    ay = r1 * np.sin(w1 * times + phase) + r2 * np.sin(w2 * times + 2 * phase)
    ax *= np.deg2rad(pattern.fov_h_deg / 2)
    ay *= np.deg2rad(pattern.fov_v_deg / 2)
    dirs = np.stack([np.tan(ax), np.tan(ay), np.ones_like(ax)], axis=1)
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True), times


@dataclasses.dataclass(frozen=True)
class ScanFrame:
    """One LiDAR frame: points (M, 3) metres in the sensor frame, the sensor-to-world pose
    it was taken from (4, 4), and its start time (s)."""

    points: np.ndarray
    sensor_to_world: np.ndarray
    time: float


def simulate_scans(
    scene,
    cam_poses,
    *,
    seed: int = 0,
    frame_seconds: float = 0.1,
    pattern: LivoxPattern = LivoxPattern(),
    range_noise: float = 0.02,
    min_range: float = 1.0,
    max_range: float = 190.0,
    lidar_to_camera=None,
    start_time: float = 0.0,
) -> list[ScanFrame]:
    """One scan frame per camera pose, the pattern continuing across frames.

    Args:
      scene: anything with `raycast(origins (M,3), directions (M,3)) -> (t, material, normal)`.
      cam_poses: (F, 4, 4) camera-to-world (repeat a pose to hold still there).
      seed: range-noise seed.
      frame_seconds: integration time per frame (Livox default 0.1 s).
      range_noise: std of the range error, metres (Avia: ~2 cm).
      min_range, max_range: returns outside are dropped (Livox lists a ~1 m close blind zone).
      lidar_to_camera: (4, 4) sensor-to-camera extrinsic; identity when None.
      start_time: pattern time of the first point, seconds.

    Returns:
      F ScanFrames (points in the sensor frame).
    """
    poses = np.asarray(cam_poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise InputError(f"cam_poses: expected (F, 4, 4) with F >= 1, got {poses.shape}")
    ext = np.eye(4) if lidar_to_camera is None else check_pose(lidar_to_camera, "lidar_to_camera")
    if frame_seconds <= 0 or range_noise < 0 or not 0 <= min_range < max_range:
        raise ConfigError("frame_seconds > 0, range_noise >= 0 and 0 <= min_range < max_range required")
    rng = np.random.default_rng(seed)
    n = max(1, int(round(frame_seconds * pattern.points_per_second)))
    frames = []
    for i, pose in enumerate(poses):
        s2w = check_pose(pose, f"cam_poses[{i}]") @ ext
        t0 = start_time + i * frame_seconds
        dirs, _ = scan_directions(t0, n, pattern)
        world_dirs = dirs @ s2w[:3, :3].T
        origins = np.broadcast_to(s2w[:3, 3], world_dirs.shape)
        t, _, _ = scene.raycast(origins, world_dirs)
        t = np.asarray(t, dtype=np.float64)
        rng_i = t + rng.normal(0.0, range_noise, size=t.shape) if range_noise > 0 else t
        ok = np.isfinite(t) & (rng_i >= min_range) & (rng_i <= max_range)
        frames.append(ScanFrame(dirs[ok] * rng_i[ok, None], s2w, t0))
    return frames


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def drift_poses(poses, *, translation_per_m: float, rotation_deg_per_m: float, seed: int = 0):
    """Simulated odometry: poses with an error that random-walks with distance travelled.

    Each step of length s adds a random translation of std `translation_per_m * sqrt(s)` and
    a random rotation of std `rotation_deg_per_m * sqrt(s)` per axis to the running error,
    which is composed on the left (a world-frame error of the whole trajectory so far, like
    the drift of LiDAR-inertial odometry). A stationary rig (s = 0) accumulates no error.

    Args:
      poses: (F, 4, 4) true poses. Returns (F, 4, 4) estimated poses; the first is exact.
    """
    poses = np.asarray(poses, dtype=np.float64)
    rng = np.random.default_rng(seed)
    err = np.eye(4)
    out = [poses[0].copy()]
    for prev, cur in zip(poses[:-1], poses[1:]):
        s = float(np.linalg.norm(cur[:3, 3] - prev[:3, 3]))
        step = np.eye(4)
        step[:3, :3] = _rotvec_to_matrix(rng.normal(0, np.deg2rad(rotation_deg_per_m) * np.sqrt(s), 3))
        step[:3, 3] = rng.normal(0, translation_per_m * np.sqrt(s), 3)
        # Rotate about the current position so rotation drift does not swing the map far away.
        about = np.eye(4)
        about[:3, 3] = cur[:3, 3]
        err = about @ step @ invert_pose(about) @ err
        out.append(err @ cur)
    return np.stack(out)


def accumulate_map(frames: list[ScanFrame], est_poses=None) -> np.ndarray:
    """World-frame map: every frame's points placed with its (estimated) sensor pose.

    Args:
      frames: ScanFrames. est_poses: optional (F, 4, 4) estimated *sensor*-to-world poses
        replacing the frames' true ones (to model odometry error).
    Returns:
      (M, 3) float64 metres; (0, 3) when no frame has points.
    """
    parts = []
    for i, fr in enumerate(frames):
        pose = fr.sensor_to_world if est_poses is None else np.asarray(est_poses[i], np.float64)
        if len(fr.points):
            parts.append(transform_points(fr.points, pose))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def voxel_downsample(points, voxel: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of edge `voxel` metres; (M', 3)."""
    pts = np.asarray(points, dtype=np.float64)
    if voxel <= 0 or len(pts) == 0:
        return pts
    keys = np.floor(pts / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inv, pts)
    return sums / counts[:, None]


def exact_depth(scene, cam_to_world, K, height: int, width: int) -> np.ndarray:
    """Exact z-depth by ray casting one ray per pixel centre; (H, W) float32, 0 = no hit."""
    pose = check_pose(cam_to_world)
    fx, fy, cx, cy = as_intrinsics(K)
    h, w = check_size(height, width)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    t, _, _ = scene.raycast(np.broadcast_to(pose[:3, 3], rays.shape), rays @ pose[:3, :3].T)
    t = np.asarray(t, dtype=np.float64)
    # Rays have z-component 1 in the camera frame, so t is the z-depth directly.
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(h, w)
