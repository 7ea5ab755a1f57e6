"""Maps scored against a synthetic scene's geometry (`tofjax.data.scenes.Scene`, axis-aligned boxes).

Truth on the grid: a voxel is solid when its interior overlaps a box; a solid voxel is surface
when one of its 6 face neighbours inside the grid is not solid (the interior of a wall can never
be seen). Scores, with a one-voxel tolerance (26-neighbourhood) because a depth sample on a face
that coincides with a voxel boundary may fall in the free voxel in front of it:
- precision: mapped-occupied voxels with a solid voxel within one voxel, over all mapped-occupied;
- recall: surface voxels within `max_range` of the camera path with a mapped-occupied voxel within
  one voxel, over those surface voxels;
- IoU = P R / (P + R - P R) (the IoU of two sets whose matched counts are these);
- the fraction of surface mapped (recall) by distance from the camera path (the nearest camera
  position, metres).
"""

from __future__ import annotations

import numpy as np

from tofjax.mapping.occupancy import OCCUPIED, GridSpec


def solid_voxels(scene, spec: GridSpec) -> np.ndarray:
    """(nx,ny,nz) bool: voxels whose interior overlaps a box of the scene."""
    solid = np.zeros(spec.shape, bool)
    lower = spec.lower
    for lo, hi in zip(np.asarray(scene.box_min, np.float64), np.asarray(scene.box_max, np.float64)):
        a = np.floor((lo - lower) / spec.voxel + 1e-6).astype(np.int64)
        b = np.ceil((hi - lower) / spec.voxel - 1e-6).astype(np.int64)
        a, b = np.maximum(a, 0), np.minimum(b, spec.shape)
        if np.all(b > a):
            solid[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = True
    return solid


def surface_voxels(solid: np.ndarray) -> np.ndarray:
    """Solid voxels with a non-solid face neighbour inside the grid (outside counts as solid)."""
    p = np.pad(solid, 1, constant_values=True)
    open_nb = np.zeros_like(solid)
    for axis in range(3):
        for shift in (-1, 1):
            open_nb |= ~np.roll(p, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return solid & open_nb


def dilate(mask: np.ndarray) -> np.ndarray:
    """26-neighbourhood dilation by one voxel."""
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, structure=np.ones((3, 3, 3), bool))


def distance_to_path(spec: GridSpec, mask: np.ndarray, camera_positions) -> np.ndarray:
    """(count(mask),) metres from each masked voxel's centre to the nearest camera position (P,3)."""
    from scipy.spatial import cKDTree

    idx = np.argwhere(mask)
    centres = spec.lower + (idx + 0.5) * spec.voxel
    d, _ = cKDTree(np.asarray(camera_positions, np.float64)).query(centres)
    return d


def score_map(states, solid, surface, surface_distance, max_range: float, bins) -> dict:
    """Precision / recall / IoU of a state grid (uint8, OCCUPIED = 2) and recall by distance.

    solid, surface: (nx,ny,nz) bool; surface_distance: (count(surface),) metres; bins: edges in
    metres. Returns precision, recall, iou, occupied (mapped-occupied voxels), surface_in_range,
    by_distance [{lo, hi, surface, mapped_fraction}].
    """
    mapped = np.asarray(states) == OCCUPIED
    n_mapped = int(mapped.sum())
    precision = float((mapped & dilate(solid)).sum() / n_mapped) if n_mapped else float("nan")
    hit = dilate(mapped)[surface]
    in_range = surface_distance <= max_range
    recall = float(hit[in_range].mean()) if in_range.any() else float("nan")
    iou = float(precision * recall / (precision + recall - precision * recall)) \
        if n_mapped and precision + recall > 0 else 0.0
    rows = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (surface_distance >= lo) & (surface_distance < hi)
        rows.append({"lo": float(lo), "hi": float(hi), "surface": int(sel.sum()),
                     "mapped_fraction": float(hit[sel].mean()) if sel.any() else float("nan")})
    return {"precision": precision, "recall": recall, "iou": iou, "occupied": n_mapped,
            "surface_in_range": int(in_range.sum()), "by_distance": rows}
