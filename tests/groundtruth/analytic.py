"""Analytic scenes for the ground-truth tests: planes z = const in the world, exact ray casts."""

from __future__ import annotations

import numpy as np


class PlanesScene:
    """Axis-aligned rectangles facing -z at depths `z`, each covering x in [x0, x1], y in [y0, y1].

    rects: list of (z, x0, x1, y0, y1). raycast returns the nearest hit (t, material, normal)
    in the `Scene.raycast` format of tofjax.data.synthetic.
    """

    def __init__(self, rects):
        self.rects = [tuple(float(v) for v in r) for r in rects]

    def raycast(self, origins, directions):
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        best = np.full(len(o), np.inf)
        mat = np.full(len(o), -1, np.int32)
        for i, (z, x0, x1, y0, y1) in enumerate(self.rects):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (z - o[:, 2]) / d[:, 2]
            p = o + t[:, None] * d
            hit = (t > 0) & (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
            closer = hit & (t < best)
            best[closer] = t[closer]
            mat[closer] = i
        normal = np.where(np.isfinite(best)[:, None], [0.0, 0.0, -1.0], 0.0).astype(np.float32)
        return best.astype(np.float32), mat, normal


def wall(z=5.0, half=100.0):
    """An infinite-ish wall facing the camera at the origin looking along +z."""
    return PlanesScene([(z, -half, half, -half, half)])
