"""The paper's GT pipeline end to end: scans -> world map -> per-pose projection + min filter."""

from __future__ import annotations

import numpy as np

from tofjax.errors import ConfigError, InputError

from .lidar import (
    LivoxPattern,
    accumulate_map,
    drift_poses,
    simulate_scans,
    voxel_downsample,
)
from .occlusion import apply_occlusion_filter, check_occlusion_filter
from .projection import (
    as_intrinsics,
    check_points,
    check_pose,
    check_size,
    project_points,
)

__all__ = ["gt_from_map", "simulate_map", "simulated_gt", "auto_window", "GT_DEFAULTS"]


def auto_window(width: int) -> int:
    """Min-filter window for an image `width` pixels wide: 3 at 160, 5 at 320, 7 at 640.

    For a fixed map the holes between projected points grow in pixels with the resolution, so
    the window must too. Calibrated on the static-vs-motion study (maps of ~1.5 M points):
    these are the smallest windows that bring the share of leaked background pixels to
    <= 0.1 %; see experiments/gt_study.py. Pass an explicit window for much denser or
    sparser maps.
    """
    steps = int(round(np.log2(max(float(width), 80.0) / 80.0)))
    return 2 * max(steps, 1) + 1

# Defaults of `simulated_gt`; every key can be overridden through **options.
GT_DEFAULTS = dict(
    points_per_second=100_000.0,  # reduced from the Avia's 240k to keep CPU data making fast
    scans_per_pose=2,             # 0.1 s frames taken at each pose (the rig pauses briefly)
    frame_seconds=0.1,
    range_noise=0.02,             # metres, Avia-like
    min_range=1.0,
    max_range=190.0,
    lidar_to_camera=None,
    drift_translation_per_m=0.0,  # odometry error of the map (0 = perfect registration)
    drift_rotation_deg_per_m=0.0,
    voxel=0.0,                    # map voxel averaging, metres (0 = keep every point)
    occlusion_filter="tolerance",  # one of occlusion.OCCLUSION_FILTERS; see README for why
    window="auto",              # odd int, or "auto" = auto_window(width)
    tau0=0.10,                  # tau0, alpha: tolerances of the "tolerance" filter only
    alpha=0.10,
    max_depth=40.0,
)


def gt_from_map(points_world, poses, K, height: int, width: int, *,
                occlusion_filter: str = GT_DEFAULTS["occlusion_filter"], window="auto",
                tau0: float = 0.10, alpha: float = 0.10, max_depth: float = 40.0) -> np.ndarray:
    """Project a world map into each pose and remove occluded points.

    Args:
      points_world: (M, 3) metres. poses: (F, 4, 4) or (4, 4) camera-to-world.
      K: (fx, fy, cx, cy) pixels or 3x3. height, width: pixels.
      occlusion_filter: "tolerance" or "min" (see `occlusion.apply_occlusion_filter`).
      window, tau0, alpha: filter parameters; window "auto" picks `auto_window(width)`;
        tau0 (metres) and alpha are used by "tolerance" only.
      max_depth: points beyond this z (metres) are not projected.

    Returns:
      (F, H, W) float32 z-depth, metres, 0 = no GT.
    """
    pts = check_points(points_world, "points_world")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape == (4, 4):
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise InputError(f"poses: expected (F, 4, 4) with F >= 1, got {poses.shape}")
    h, w = check_size(height, width)
    K = as_intrinsics(K)
    check_occlusion_filter(occlusion_filter)   # before the projections, not after
    if window == "auto":
        window = auto_window(w)
    out = np.zeros((len(poses), h, w), np.float32)
    for i, pose in enumerate(poses):
        check_pose(pose, f"poses[{i}]")
        d = project_points(pts, pose, K, h, w, max_depth=max_depth)
        out[i] = apply_occlusion_filter(d, occlusion_filter, window=window, tau0=tau0, alpha=alpha)
    return out


def simulate_map(scene, poses, seed: int, **options) -> np.ndarray:
    """Simulated LiDAR scans along `poses` accumulated into a world map (M, 3) metres.

    Each pose is held for `scans_per_pose` frames; with a non-zero drift the frames are placed
    with drifting odometry poses instead of the true ones. Options as in `GT_DEFAULTS`.
    """
    opt = {**GT_DEFAULTS, **options}
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise InputError(f"poses: expected (F, 4, 4) with F >= 1, got {poses.shape}")
    reps = int(opt["scans_per_pose"])
    if reps < 1:
        raise InputError(f"scans_per_pose: must be >= 1, got {reps}")
    scan_poses = np.repeat(poses, reps, axis=0)
    frames = simulate_scans(
        scene, scan_poses, seed=seed, frame_seconds=opt["frame_seconds"],
        pattern=LivoxPattern(points_per_second=opt["points_per_second"]),
        range_noise=opt["range_noise"], min_range=opt["min_range"], max_range=opt["max_range"],
        lidar_to_camera=opt["lidar_to_camera"],
    )
    est = None
    if opt["drift_translation_per_m"] > 0 or opt["drift_rotation_deg_per_m"] > 0:
        true = np.stack([f.sensor_to_world for f in frames])
        est = drift_poses(true, translation_per_m=opt["drift_translation_per_m"],
                          rotation_deg_per_m=opt["drift_rotation_deg_per_m"], seed=seed + 1)
    return voxel_downsample(accumulate_map(frames, est), opt["voxel"])


def simulated_gt(scene, poses, K, height: int, width: int, seed: int, **options) -> np.ndarray:
    """Reconstruction-based GT for a synthetic sequence (used by `make-data --gt-source
    reconstruction`): simulate Livox-like scans along `poses`, accumulate a world map, project
    it into every pose with a z-buffer and remove occluded points with the occlusion filter
    (`occlusion_filter` option: "tolerance" or "min").

    Args:
      scene: a `tofjax.data.synthetic` Scene (anything with `raycast`).
      poses: (F, 4, 4) camera-to-world. K: (fx, fy, cx, cy). height, width: pixels.
      seed: scan-noise seed. options: overrides of `GT_DEFAULTS` (unknown keys are an error).

    Returns:
      (F, H, W) float32 z-depth metres, 0 = no GT.
    """
    unknown = set(options) - set(GT_DEFAULTS)
    if unknown:
        raise ConfigError(f"simulated_gt: unknown options {sorted(unknown)} (known: {sorted(GT_DEFAULTS)})")
    opt = {**GT_DEFAULTS, **options}
    check_size(height, width)
    check_occlusion_filter(opt["occlusion_filter"])   # fail before the slow scan simulation
    world = simulate_map(scene, poses, seed, **opt)
    if len(world) == 0:
        raise InputError("simulated_gt: the simulated scans returned no points (nothing in range)")
    return gt_from_map(world, poses, K, height, width, occlusion_filter=opt["occlusion_filter"],
                       window=opt["window"], tau0=opt["tau0"], alpha=opt["alpha"],
                       max_depth=opt["max_depth"])
