"""Sample assembly: sparse depth -> fixed-size point set with a mask, multi-scale GT.

Point features are the reference's encoding, tofjax.ops.points (POINT_COLUMNS).
"""

from __future__ import annotations

import numpy as np

from tofjax.ops.points import POINT_COLUMNS, encode_points


def sparse_to_points(sparse: np.ndarray, rgb: np.ndarray, K, num_points: int, rng: np.random.Generator):
    """Back-project the valid pixels of a sparse map into exactly num_points rows.

    sparse (H,W) metres (0 = missing); rgb (H,W,3) float in [0,1]; K (4,) fx, fy, cx, cy.
    More valid pixels than num_points: a subsample drawn with rng (so keyed on the record);
    fewer: zero rows with mask False. Returns points (N,8) float32 and mask (N,) bool.
    Selected points keep raster order, which makes them independent of how rng is consumed
    beyond the choice itself.
    """
    v, u = np.nonzero(sparse > 0)
    if len(v) > num_points:
        keep = np.sort(rng.choice(len(v), size=num_points, replace=False))
        v, u = v[keep], u[keep]
    n = len(v)
    pts = np.zeros((num_points, len(POINT_COLUMNS)), np.float32)
    pts[:n] = encode_points(v, u, sparse[v, u], K, rgb[v, u])
    mask = np.zeros(num_points, bool)
    mask[:n] = True
    return pts, mask


def max_pool2(depth: np.ndarray) -> np.ndarray:
    """2x2 max pooling of a (H,W) or (H,W,1) map (H, W cropped to even), as the loss uses."""
    h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
    d = depth[:h, :w]
    return d.reshape(h // 2, 2, w // 2, 2, *d.shape[2:]).max(axis=(1, 3))


def multiscale_gt(gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gt, gt_2, gt_4): full, 1/2 and 1/4 resolution by repeated 2x2 max pooling."""
    g2 = max_pool2(gt)
    return gt, g2, max_pool2(g2)


def assemble_sample(rgb: np.ndarray, sparse: np.ndarray, gt: np.ndarray, K, num_points: int,
                    rng: np.random.Generator, *, max_depth: float) -> dict:
    """One sample of the CONTRACTS batch format (without the batch axis).

    rgb (H,W,3) uint8 or float in [0,1]; sparse, gt (H,W) metres. Returns rgb (H,W,3),
    sparse_depth (H,W,1), points (N,8), gt (H,W,1), K (4,) float32 and point_mask (N,) bool.
    """
    rgb = np.asarray(rgb)
    rgb = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)
    sparse = np.clip(np.asarray(sparse, np.float32), 0.0, max_depth)
    gt = np.clip(np.asarray(gt, np.float32), 0.0, max_depth)
    pts, mask = sparse_to_points(sparse, rgb, K, num_points, rng)
    return {"rgb": rgb, "sparse_depth": sparse[..., None], "points": pts, "point_mask": mask,
            "gt": gt[..., None], "K": np.asarray(K, np.float32)}
