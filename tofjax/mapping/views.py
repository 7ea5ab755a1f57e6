"""2-D views of a 3-D state grid (UNSEEN / FREE / OCCUPIED): a band of heights collapsed to a plan
(any occupied voxel in the column -> occupied, else any free -> free, else unknown), and images.

`up` is (world axis, sign): heights are sign * coordinate[axis], metres. A plan's rows and columns
are the two other world axes in increasing order (rows = the first, columns = the second), so
plan[i, j] is the column at world coordinates (centres(a)[i], centres(b)[j]).
"""

from __future__ import annotations

import numpy as np

from tofjax.mapping.occupancy import FREE, OCCUPIED, UNSEEN, GridSpec

# BGR colours of the images: unknown grey, free white, occupied black.
COLOURS = {UNSEEN: (150, 150, 150), FREE: (255, 255, 255), OCCUPIED: (0, 0, 0)}


def plan_axes(up_axis: int) -> tuple[int, int]:
    a, b = (ax for ax in range(3) if ax != up_axis)
    return a, b


def band_plan(states, spec: GridSpec, up: tuple[int, float], lo: float, hi: float) -> np.ndarray:
    """(n_a, n_b) uint8 plan of the voxels whose centre height lies in [lo, hi] metres (at least
    the one layer nearest to (lo + hi) / 2)."""
    states = np.asarray(states)
    axis, sign = up
    h = sign * spec.centers(axis)
    layers = np.flatnonzero((h >= lo) & (h <= hi))
    if layers.size == 0:
        layers = np.array([int(np.argmin(np.abs(h - (lo + hi) / 2)))])
    band = np.take(states, layers, axis=axis)
    occ = (band == OCCUPIED).any(axis=axis)
    free = (band == FREE).any(axis=axis)
    plan = np.where(occ, OCCUPIED, np.where(free, FREE, UNSEEN)).astype(np.uint8)
    a, b = plan_axes(axis)
    return plan if a < b else plan.T


def plan_coords(spec: GridSpec, up_axis: int, points) -> np.ndarray:
    """(P,2) float plan cell coordinates (row, col) of world points (P,3) metres."""
    a, b = plan_axes(up_axis)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    lo = spec.lower
    return np.stack([(p[:, a] - lo[a]) / spec.voxel - 0.5, (p[:, b] - lo[b]) / spec.voxel - 0.5], axis=1)


def plan_image(plan, spec: GridSpec, up: tuple[int, float], path_points=None, title: str = "",
               min_size: int = 480) -> np.ndarray:
    """BGR uint8 image of a plan seen from above: camera path in red (start as a circle), a 1 m
    scale bar, a legend and a title. Seen from above means the image's x and y are the plan's
    axes turned so that the view is not mirrored."""
    import cv2

    axis, sign = up
    a, b = plan_axes(axis)
    img = np.zeros(plan.shape + (3,), np.uint8)
    for state, colour in COLOURS.items():
        img[plan == state] = colour
    # image x along axis a, image y along axis b; from above (looking along -up) that is mirrored
    # when e_a x e_b points down, and then image y runs the other way.
    e = np.eye(3)
    right_handed = float(np.cross(e[a], e[b])[axis]) * sign > 0
    img = np.transpose(img, (1, 0, 2))                       # rows = b, cols = a
    pts = None if path_points is None else plan_coords(spec, axis, path_points)[:, ::-1]   # (b, a)
    if right_handed:                                         # b up in the image
        img = img[::-1]
        if pts is not None:
            pts[:, 0] = plan.shape[1] - 1 - pts[:, 0]
    scale = max(1, int(np.ceil(min_size / max(img.shape[:2]))))
    img = np.ascontiguousarray(np.repeat(np.repeat(img, scale, axis=0), scale, axis=1))
    if pts is not None and len(pts):
        xy = np.round((pts[:, ::-1] + 0.5) * scale).astype(np.int32)      # (x = col, y = row)
        cv2.polylines(img, [xy.reshape(-1, 1, 2)], False, (0, 0, 255), max(1, scale // 2))
        cv2.circle(img, tuple(int(v) for v in xy[0]), max(3, scale), (0, 0, 255), -1)
    pad = np.full((40, img.shape[1], 3), 255, np.uint8)
    img = np.concatenate([pad, img], axis=0)
    bar = int(round(1.0 / spec.voxel * scale))
    cv2.line(img, (8, 30), (8 + bar, 30), (0, 0, 0), 2)
    cv2.putText(img, "1 m", (12 + bar, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "white free, black occupied, grey unknown, red camera path", (8, 14),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (60 + bar, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img
