"""Classical depth-completion baselines, scored by the same metric code as the network.

They give every table a floor: a learned model that does not beat "copy the nearest measurement"
has learned nothing. Both work on one (H,W) sparse depth map in metres (0 = missing) on the host.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from tofjax.errors import ConfigError

BASELINES = ("nearest", "idw")


def nearest_fill(sparse: np.ndarray) -> np.ndarray:
    """Each pixel takes the depth of the nearest valid pixel (Euclidean in pixels). (H,W) -> (H,W)."""
    sparse = np.asarray(sparse, np.float32)
    valid = sparse > 0
    if not valid.any():
        return np.zeros_like(sparse)
    # distance_transform_edt measures distance to the nearest zero, so feed it "missing" as nonzero.
    _, (rows, cols) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return sparse[rows, cols]


def idw_fill(sparse: np.ndarray, k: int = 8, power: float = 2.0) -> np.ndarray:
    """Inverse-distance weighting of the k nearest valid pixels, weights 1/d^power. (H,W) -> (H,W).

    Valid pixels keep their measurement (distance 0 would divide by zero).
    """
    sparse = np.asarray(sparse, np.float32)
    valid = sparse > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        return np.zeros_like(sparse)
    pts = np.argwhere(valid).astype(np.float64)
    vals = sparse[valid].astype(np.float64)
    h, w = sparse.shape
    grid = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1).reshape(-1, 2)
    k = min(k, n_valid)
    dist, idx = cKDTree(pts).query(grid, k=k)
    dist = dist.reshape(len(grid), k)
    idx = idx.reshape(len(grid), k)
    weights = 1.0 / np.maximum(dist, 1e-6) ** power
    out = (weights * vals[idx]).sum(1) / weights.sum(1)
    out = out.reshape(h, w).astype(np.float32)
    out[valid] = sparse[valid]
    return out


def run_baseline(name: str, sparse_depth: np.ndarray) -> np.ndarray:
    """Apply baseline `name` to a batch: sparse_depth (B,H,W,1) metres -> dense (B,H,W,1)."""
    fn = {"nearest": nearest_fill, "idw": idw_fill}.get(name)
    if fn is None:
        raise ConfigError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    sparse_depth = np.asarray(sparse_depth)
    return np.stack([fn(s[..., 0]) for s in sparse_depth])[..., None]
