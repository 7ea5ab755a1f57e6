"""Project a world-frame point cloud into a pinhole camera as a z-buffered depth map.

Conventions (shared with `tofjax.data.synthetic`, see docs/CONTRACTS.md):

* `cam_to_world` is a 4x4 rigid transform mapping camera coordinates to world coordinates,
  metres; camera axes are OpenCV's (x right, y down, z forward).
* `K` is `(fx, fy, cx, cy)` in pixels (or a 3x3 matrix); pixel centres sit at integer
  coordinates, so a point projecting to (u, v) lands in column `floor(u + 0.5)`, row
  `floor(v + 0.5)` (the OpenCV convention; `cx = (W - 1) / 2` is the image centre).
* Depth maps are z-depth (along the optical axis), float32 metres, 0 = empty.

The z-buffer keeps the nearest point per pixel with `np.minimum.at`, which numpy >= 1.25 runs
as a fast unbuffered scatter (measured ~170 M scatters/s on one core here, against ~50 M/s for
a single int64 key sort and ~4 M/s for a depth argsort plus last-write-wins scatter).
"""

from __future__ import annotations

import numpy as np

from tofjax.errors import InputError

__all__ = [
    "as_intrinsics",
    "check_points",
    "check_pose",
    "check_size",
    "invert_pose",
    "transform_points",
    "project_points",
    "backproject_depth",
]


def check_points(points, name: str = "points") -> np.ndarray:
    """Validate a point cloud: (M, 3) finite floats, M >= 1. Returns float64 (M, 3)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected shape (M, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise InputError(f"{name}: the point cloud is empty (M = 0)")
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(f"{name}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr).all(axis=1)
        raise InputError(f"{name}: {int(bad.sum())} of {arr.shape[0]} points are not finite (NaN/inf)")
    return arr


def check_pose(pose, name: str = "cam_to_world", atol: float = 1e-4) -> np.ndarray:
    """Validate a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: pose contains non-finite values")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise InputError(f"{name}: last row must be [0 0 0 1], got {arr[3].tolist()}")
    rot = arr[:3, :3]
    err = np.abs(rot.T @ rot - np.eye(3)).max()
    if err > atol or np.linalg.det(rot) < 0:
        raise InputError(
            f"{name}: not a rigid transform (|R^T R - I| = {err:.2e}, det R = {np.linalg.det(rot):.4f})"
        )
    return arr


def check_size(height, width) -> tuple[int, int]:
    """Validate an image size; both must be integers >= 1."""
    h, w = int(height), int(width)
    if h != height or w != width or h < 1 or w < 1:
        raise InputError(f"image size: height and width must be integers >= 1, got {height} x {width}")
    return h, w


def as_intrinsics(K) -> np.ndarray:
    """Accept (fx, fy, cx, cy) or a 3x3 camera matrix; return float64 (4,)."""
    arr = np.asarray(K, dtype=np.float64)
    if arr.shape == (3, 3):
        arr = np.array([arr[0, 0], arr[1, 1], arr[0, 2], arr[1, 2]])
    if arr.shape != (4,):
        raise InputError(f"K: expected (fx, fy, cx, cy) or a 3x3 matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all() or arr[0] <= 0 or arr[1] <= 0:
        raise InputError(f"K: focal lengths must be finite and > 0, got {arr.tolist()}")
    return arr


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (R^T, -R^T t), exact for rigid inputs."""
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def _transform_columns(points: np.ndarray, transform: np.ndarray, rows=(0, 1, 2)):
    # Column-wise multiply-adds: ~4x faster than `points @ R.T` for (M, 3) here, because
    # matmul with an inner dimension of 3 does not reach BLAS efficiency.
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r, t = transform[:3, :3], transform[:3, 3]
    return [r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i] for i in rows]


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (M, 3) points; returns (M, 3) float64."""
    return np.stack(_transform_columns(np.asarray(points, np.float64), transform), axis=1)


def project_points(
    points_world,
    cam_to_world,
    K,
    height: int,
    width: int,
    *,
    min_depth: float = 1e-3,
    max_depth: float = np.inf,
    return_index: bool = False,
):
    """Z-buffer a world-frame cloud into a depth map.

    Args:
      points_world: (M, 3) metres, world frame.
      cam_to_world: (4, 4) camera-to-world rigid transform.
      K: (fx, fy, cx, cy) pixels, or a 3x3 matrix.
      height, width: image size in pixels.
      min_depth, max_depth: keep points with min_depth < z <= max_depth (metres).
      return_index: also return, per pixel, the index of the winning point (-1 = empty).

    Returns:
      depth (H, W) float32 metres, 0 = no point; with `return_index`, also (H, W) int64.
    """
    pts = check_points(points_world, "points_world")
    pose = check_pose(cam_to_world)
    fx, fy, cx, cy = as_intrinsics(K)
    h, w = check_size(height, width)

    xc, yc, z = _transform_columns(pts, invert_pose(pose))
    # Points behind the camera give negative or huge u, v and fail the image test below;
    # dividing by a clipped z keeps that free of warnings without a separate compaction.
    zs = np.maximum(z, min_depth)
    # Round to the nearest pixel centre (integer coordinates are centres).
    u = np.floor(fx * xc / zs + (cx + 0.5))
    v = np.floor(fy * yc / zs + (cy + 0.5))
    keep = (z > min_depth) & (z <= max_depth) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    src = np.flatnonzero(keep)
    z = z[src].astype(np.float32)
    lin = v[src].astype(np.int64) * w + u[src].astype(np.int64)

    buf = np.full(h * w, np.inf, np.float32)
    np.minimum.at(buf, lin, z)
    depth = np.where(np.isfinite(buf), buf, 0.0).astype(np.float32).reshape(h, w)
    if not return_index:
        return depth
    # Recover the winner per pixel: among points whose depth equals the buffer value,
    # any one is a valid answer (ties are the same depth).
    win = z == buf[lin]
    index = np.full(h * w, -1, np.int64)
    index[lin[win]] = src[win]
    return depth, index.reshape(h, w)


def backproject_depth(depth, K, cam_to_world=None, *, stride: int = 1) -> np.ndarray:
    """Lift a z-depth map to 3D points (inverse of `project_points` for one point per pixel).

    Args:
      depth: (H, W) metres, 0 / non-finite = missing.
      K: (fx, fy, cx, cy) pixels or 3x3.
      cam_to_world: optional (4, 4); when given, points are returned in the world frame.
      stride: take every stride-th row and column (subsampling for big maps).

    Returns:
      (M, 3) float64 metres, M = number of valid (sampled) pixels.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise InputError(f"depth: expected a non-empty (H, W) map, got shape {d.shape}")
    fx, fy, cx, cy = as_intrinsics(K)
    v, u = np.mgrid[0 : d.shape[0] : stride, 0 : d.shape[1] : stride]
    z = d[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    z, u, v = z[ok], u[ok], v[ok]
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    if cam_to_world is not None:
        pts = transform_points(pts, check_pose(cam_to_world))
    return pts
