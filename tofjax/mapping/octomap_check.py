"""Cross-check against OctoMap: the same scans into an `octomap.OcTree` (the optional extra
`octomap-python`, `pip install -e ".[octomap]"`) at the same resolution, range and sensor model,
read back on our grid and compared voxel by voxel.

OcTree keys are floor(coordinate / resolution) + 2^15, ours floor(coordinate / voxel) minus the
grid's origin key, so a grid whose origin is a multiple of the voxel has the same voxel
boundaries. The tree is unbounded; only the voxels inside the grid are compared.
"""

from __future__ import annotations

import time

import numpy as np

from tofjax.errors import MissingExtraError
from tofjax.mapping.occupancy import FREE, OCCUPIED, UNSEEN, GridSpec, MapParams

STATES = ("unknown", "free", "occupied")


def import_octomap():
    """The `octomap` module, or an ImportError saying how to install it."""
    try:
        import octomap
    except ImportError:
        raise MissingExtraError("the OctoMap cross-check needs octomap-python: pip install -e \".[octomap]\" "
                          "(or pip install octomap-python)") from None
    return octomap


def make_octree(spec: GridSpec, params: MapParams):
    """An empty OcTree at spec.voxel with params' hit / miss / clamping / threshold."""
    octomap = import_octomap()
    tree = octomap.OcTree(spec.voxel)
    tree.setProbHit(params.p_hit)
    tree.setProbMiss(params.p_miss)
    tree.setClampingThresMin(params.clamp_min)
    tree.setClampingThresMax(params.clamp_max)
    tree.setOccupancyThres(params.occupied_threshold)
    return tree


def insert_scan(tree, origin, points, params: MapParams) -> None:
    """insertPointCloud of world-frame points (R,3) metres (valid ones only) seen from origin (3,)."""
    pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    tree.insertPointCloud(pts, np.asarray(origin, np.float64).reshape(3), maxrange=float(params.max_range))


def octree_states(tree, spec: GridSpec, params: MapParams):
    """The tree read back on the grid: states (nx,ny,nz) uint8 UNSEEN / FREE / OCCUPIED and log-odds
    (nx,ny,nz) float32 (0 where unseen). Pruned leaves are expanded to their voxels."""
    states = np.zeros(spec.shape, np.uint8)
    log_odds = np.zeros(spec.shape, np.float32)
    res = spec.voxel
    lo = np.asarray(spec.origin_key, np.int64)
    hi = lo + np.asarray(spec.shape, np.int64)
    for leaf in tree.begin_leafs():
        size = leaf.getSize()
        n = max(int(round(size / res)), 1)
        kmin = np.round((np.asarray(leaf.getCoordinate(), np.float64) - size / 2) / res).astype(np.int64)
        a, b = np.maximum(kmin, lo), np.minimum(kmin + n, hi)
        if np.any(a >= b):
            continue
        sl = tuple(slice(int(a[i] - lo[i]), int(b[i] - lo[i])) for i in range(3))
        occupied = tree.isNodeOccupied(leaf)
        states[sl] = OCCUPIED if occupied else FREE
        log_odds[sl] = float(np.log(leaf.getOccupancy() / (1.0 - leaf.getOccupancy())))
    return states, log_odds


def compare_states(ours, theirs) -> dict:
    """Voxel agreement of two state grids (uint8 UNSEEN / FREE / OCCUPIED, same shape).

    Returns counts: confusion[i][j] = voxels ours i and theirs j (order STATES); observed = seen by
    either; agree = same state among those; occupied_iou, free_iou.
    """
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    if ours.shape != theirs.shape:
        raise ValueError(f"compare_states: shapes {ours.shape} and {theirs.shape} differ")
    conf = np.zeros((3, 3), np.int64)
    for i in (UNSEEN, FREE, OCCUPIED):
        for j in (UNSEEN, FREE, OCCUPIED):
            conf[i, j] = int(np.count_nonzero((ours == i) & (theirs == j)))
    observed = int(conf.sum() - conf[UNSEEN, UNSEEN])
    agree = int(conf[FREE, FREE] + conf[OCCUPIED, OCCUPIED])

    def iou(s):
        union = int(conf[s].sum() + conf[:, s].sum() - conf[s, s])
        return float(conf[s, s] / union) if union else 1.0

    return {"confusion": conf.tolist(), "observed": observed, "agree": agree,
            "agree_fraction": agree / observed if observed else 1.0,
            "occupied_iou": iou(OCCUPIED), "free_iou": iou(FREE)}


def octomap_agreement(frames, grid, spec, params, progress) -> dict:
    """The frames' scans in an OcTree, compared voxel by voxel with `grid` (compare_states)."""
    from tqdm.auto import tqdm

    from tofjax.mapping import occupancy as occ

    tree = make_octree(spec, params)
    t0 = time.perf_counter()
    for f in tqdm(frames, desc="octomap", unit="frame", disable=not progress):
        origin, pts, valid = (np.asarray(a) for a in occ.depth_rays(f["depth"], f["K"], f["pose"], params.stride))
        insert_scan(tree, origin, pts[valid], params)
    seconds = time.perf_counter() - t0
    theirs, their_lo = octree_states(tree, spec, params)
    ours = np.asarray(occ.classify(grid, params))
    out = compare_states(ours, theirs)
    both = (ours > 0) & (theirs > 0)
    out["max_log_odds_difference"] = float(np.abs(np.asarray(grid.log_odds)[both] - their_lo[both]).max()) \
        if both.any() else 0.0
    out["octomap_insert_seconds"] = seconds
    return out
