"""A map from a list of depth frames: the bounds they need, the insertion loop, the saved grid.

Frames are dicts with depth (H,W) z-depth metres, K (4,) pixels and pose (4,4) camera-to-world.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from tofjax.errors import ConfigError
from tofjax.mapping import occupancy as occ


def frame_extent(depth, K, pose, params: occ.MapParams) -> tuple[np.ndarray, np.ndarray]:
    """(lower (3,), upper (3,)) metres of the camera centre and every ray the frame casts (cut at
    max_range), with numpy (no compile)."""
    depth = np.asarray(depth, np.float64)[::params.stride, ::params.stride]
    fx, fy, cx, cy = np.asarray(K, np.float64)
    pose = np.asarray(pose, np.float64)
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]] * params.stride
    ok = np.isfinite(depth) & (depth > 0)
    z = depth[ok]
    cam = np.stack([(u[ok] - cx) / fx * z, (v[ok] - cy) / fy * z, z], axis=1)
    o = pose[:3, 3]
    pts = cam @ pose[:3, :3].T + o
    dist = np.linalg.norm(pts - o, axis=1, keepdims=True)
    pts = np.where(dist > params.max_range, o + (pts - o) * (params.max_range / np.maximum(dist, 1e-30)), pts)
    pts = np.concatenate([pts, o[None]])
    return pts.min(axis=0), pts.max(axis=0)


def bounds_for_frames(frames, params: occ.MapParams, voxel: float, margin: float = 0.2,
                      max_voxels: int = 150_000_000) -> occ.GridSpec:
    """The grid that holds every ray of the frames (plus `margin` metres); a ValueError if it would
    exceed max_voxels (pass explicit bounds, a larger voxel or a shorter max_range)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for f in frames:
        a, b = frame_extent(f["depth"], f["K"], f["pose"], params)
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
    spec = occ.grid_for_bounds(lo - margin, hi + margin, voxel)
    if spec.size > max_voxels:
        raise ConfigError(f"the frames span {np.round(hi - lo, 1).tolist()} m: {spec.size / 1e6:.0f} M voxels of "
                         f"{voxel} m, more than {max_voxels / 1e6:.0f} M; give --bounds, a larger --voxel or a "
                         "shorter --max_range")
    return spec


def build_map(frames, spec: occ.GridSpec, params: occ.MapParams, progress=None) -> occ.OccupancyGrid:
    """Insert the frames in order (one compile per depth-map size), camera centres' voxels from the
    host (`occupancy.origin_voxel_key`)."""
    insert = occ.make_inserter(spec, params)
    grid = occ.empty_grid(spec)
    for f in frames:
        grid = insert(grid, np.asarray(f["depth"], np.float32), np.asarray(f["K"], np.float32),
                      np.asarray(f["pose"], np.float32), origin_key=occ.origin_voxel_key(f["pose"], spec.voxel))
        if progress is not None:
            progress.update(1)
    return grid


def save_grid(path: str, grid: occ.OccupancyGrid, spec: occ.GridSpec, params: occ.MapParams, **extra) -> None:
    """The grid as an .npz, written atomically: log_odds (nx,ny,nz) float32, observed bool, states
    uint8 (0 unknown, 1 free, 2 occupied), voxel (metres), origin_key (3,) int, lower (3,) metres,
    params (JSON of MapParams), and `extra` arrays (e.g. poses)."""
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, log_odds=np.asarray(grid.log_odds), observed=np.asarray(grid.observed),
                        states=np.asarray(occ.classify(grid, params)), voxel=np.float64(spec.voxel),
                        origin_key=np.asarray(spec.origin_key, np.int64), lower=spec.lower,
                        params=np.array(json.dumps(dataclasses.asdict(params))), **extra)
    os.replace(tmp, path)


def load_grid(path: str):
    """(OccupancyGrid, GridSpec, MapParams, the npz's other arrays as a dict) from save_grid's file."""
    from tofjax.errors import DataError

    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot read the grid ({type(e).__name__})") from None
    missing = [k for k in ("log_odds", "observed", "voxel", "origin_key", "params") if k not in data]
    if missing:
        raise DataError(f"{path}: not a tofjax map (missing {missing})")
    spec = occ.GridSpec(float(data["voxel"]), tuple(int(v) for v in data["origin_key"]), data["log_odds"].shape)
    params = occ.MapParams(**json.loads(str(data["params"])))
    grid = occ.OccupancyGrid(data["log_odds"], data["observed"])
    rest = {k: v for k, v in data.items() if k not in ("log_odds", "observed", "voxel", "origin_key", "params")}
    return grid, spec, params, rest
