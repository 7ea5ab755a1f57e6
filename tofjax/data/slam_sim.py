"""Sparse visual-SLAM map points: image keypoints with triangulation-like depth error.

A monocular/stereo SLAM system triangulates its map points at image corners; their depth
error grows with depth squared (sigma_z = z^2 * sigma_px / (f * baseline)), a few are
outright wrong (bad matches), and the system keeps only a bounded number per frame. Unlike
the ToF, these points reach as far as there is texture: tens of metres.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from tofjax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class SlamConfig:
    """detector: "orb", "fast" or "gftt"; max_points caps the count at 640x480 (scaled by area)."""

    detector: str = "orb"
    max_points: int = 400
    sigma_coeff: float = 0.003        # sigma_z = sigma_coeff * z^2 (0.5 px over a ~0.3 m baseline)
    outlier_fraction: float = 0.03
    max_depth: float = 40.0
    # Per-frame multiplicative depth error exp(N(0, sigma)) shared by all points of the frame: the
    # pose / scale error that bundle adjustment removes. 0 = none (a BA-refined map).
    frame_scale_sigma: float = 0.0


# The SLAM table of the paper as simulated variants of the default (ORB-SLAM3-like: Oriented FAST
# keypoints, bundle-adjusted map). name -> (folder beside sparse/ that `make-data --slam_variants`
# writes, SlamConfig). SuperPoint-SLAM has no variant: its learned detector needs weights that
# cannot be fetched offline here.
SLAM_VARIANTS = {
    # VINS-Mono tracks Shi-Tomasi corners (cv2 GFTT): other pixels, same depth model.
    "shi_tomasi": ("sparse_visual_shi_tomasi", SlamConfig(detector="gftt")),
    # No backend optimisation: the same ORB points, but triangulated from tracking-only poses.
    # Without BA (i) depth noise is not averaged over many views (sigma x3), (ii) bad matches are
    # not rejected as reprojection outliers (3 % -> 15 %), and (iii) each frame carries its
    # uncorrected pose / scale drift (a 5 % per-frame scale error).
    "no_ba": ("sparse_visual_no_ba", SlamConfig(sigma_coeff=0.009, outlier_fraction=0.15,
                                                frame_scale_sigma=0.05)),
}


def detect_keypoints(rgb: np.ndarray, cfg: SlamConfig = SlamConfig()) -> np.ndarray:
    """(K,2) int64 pixel (v,u) of keypoints, strongest first, at most the (area-scaled) cap."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    cap = max(8, int(round(cfg.max_points * h * w / (640 * 480))))
    if cfg.detector == "orb":
        # ORB needs a border of its patch size; shrink it on small images.
        border = int(max(3, min(31, min(h, w) // 4)))
        det = cv2.ORB_create(nfeatures=cap, edgeThreshold=border, patchSize=border, fastThreshold=10)
        kps = det.detect(gray, None)
    elif cfg.detector == "fast":
        kps = cv2.FastFeatureDetector_create(threshold=15, nonmaxSuppression=True).detect(gray, None)
    elif cfg.detector == "gftt":
        kps = cv2.GFTTDetector_create(maxCorners=cap, qualityLevel=0.01, minDistance=max(2, w // 100)).detect(gray, None)
    else:
        raise ConfigError(f"SlamConfig.detector: unknown detector {cfg.detector!r}; use orb, fast or gftt")
    if not kps:
        return np.zeros((0, 2), np.int64)
    pts = np.array([k.pt for k in kps], np.float64)
    resp = np.array([k.response for k in kps], np.float64)
    # Strongest first, ties broken by position, so the cap is deterministic.
    order = np.lexsort((pts[:, 0], pts[:, 1], -resp))[:cap]
    vu = np.stack([np.round(pts[order, 1]), np.round(pts[order, 0])], 1).astype(np.int64)
    vu[:, 0] = np.clip(vu[:, 0], 0, h - 1)
    vu[:, 1] = np.clip(vu[:, 1], 0, w - 1)
    return vu


def simulate_visual_points(rgb: np.ndarray, gt_depth: np.ndarray, seed,
                           cfg: SlamConfig = SlamConfig()) -> np.ndarray:
    """Visual-only sparse depth (H,W) float32 metres, 0 = no point.

    rgb (H,W,3) uint8; gt_depth (H,W) metres (0 = unknown: no point there); seed anything
    numpy's default_rng accepts.
    """
    rng = np.random.default_rng(seed)
    vu = detect_keypoints(rgb, cfg)
    out = np.zeros(gt_depth.shape, np.float32)
    if len(vu) == 0:
        return out
    z = gt_depth[vu[:, 0], vu[:, 1]].astype(np.float64)
    ok = (z > 0) & (z <= cfg.max_depth)
    vu, z = vu[ok], z[ok]
    noisy = z + rng.normal(0.0, 1.0, z.shape) * cfg.sigma_coeff * z ** 2
    bad = rng.random(z.shape) < cfg.outlier_fraction
    # A bad match lands anywhere along the ray: a log-uniform depth error of up to x3.
    noisy = np.where(bad, z * np.exp(rng.uniform(-np.log(3), np.log(3), z.shape)), noisy)
    if cfg.frame_scale_sigma > 0:  # drawn last, so the other draws match the BA-refined map's
        noisy = noisy * np.exp(rng.normal(0.0, cfg.frame_scale_sigma))
    noisy = np.clip(noisy, 0.1, cfg.max_depth)
    out[vu[:, 0], vu[:, 1]] = noisy.astype(np.float32)
    return out


def combine_tof_visual(tof: np.ndarray, visual: np.ndarray) -> np.ndarray:
    """ToF&Visual map: ToF where it has a return, visual points elsewhere. (H,W) float32."""
    return np.where(tof > 0, tof, visual).astype(np.float32)
