"""The reference's training augmentations, in numpy/OpenCV, driven by an explicit Generator.

Order (as the reference): horizontal flip (p 0.5), rotation uniform in [-5, 5] degrees with
nearest-neighbour sampling (depth must not be interpolated across edges), colour jitter
(brightness 0.5, contrast 0.3, saturation 0.4, hue 0.1), then on the sparse depth only:
multiplicative Gaussian noise N(1, 0.05) with p 0.15 and free-form hole masks with p 0.2.

OpenCV is imported by the functions that use it: the configs import AugmentConfig, and the
model's programs run where OpenCV is not installed (experiments/device/).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    flip_p: float = 0.5
    rotation_deg: float = 5.0
    brightness: float = 0.5
    contrast: float = 0.3
    saturation: float = 0.4
    hue: float = 0.1
    depth_noise_p: float = 0.15
    depth_noise_sigma: float = 0.05
    hole_p: float = 0.2


def _gray(rgb):
    return rgb @ np.array([0.299, 0.587, 0.114], np.float32)


def color_jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()):
    """(H,W,3) float32 in [0,1] -> jittered, clipped to [0,1]. Factors drawn as torchvision does."""
    import cv2
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    h = rng.uniform(-cfg.hue, cfg.hue)
    # In place, one pass per operation: at 640x480 this is the loader's largest cost per sample
    # (bit for bit the values of the plain expression, clip(m + c (x - m), 0, 1) and so on).
    out = rgb * b
    np.clip(out, 0, 1, out=out)
    mean = _gray(out).mean()
    out -= mean
    out *= c
    out += mean
    np.clip(out, 0, 1, out=out)
    g = _gray(out)[..., None]
    out -= g
    out *= s
    out += g
    np.clip(out, 0, 1, out=out)
    hsv = cv2.cvtColor(out.astype(np.float32, copy=False), cv2.COLOR_RGB2HSV)  # float32: H in [0, 360)
    hue = hsv[..., 0]
    hue += 360.0 * h
    np.mod(hue, 360.0, out=hue)
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    np.clip(out, 0, 1, out=out)
    return out.astype(np.float32, copy=False)


def free_form_mask(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """(H,W) bool mask of random brush strokes (free-form holes), sized relative to the image."""
    import cv2
    mask = np.zeros((height, width), np.uint8)
    scale = max(height, width) / 640.0
    for _ in range(int(rng.integers(1, 6))):
        x, y = rng.uniform(0, width), rng.uniform(0, height)
        thick = max(1, int(round(rng.uniform(10, 40) * scale)))
        for _ in range(int(rng.integers(2, 6))):
            ang, length = rng.uniform(0, 2 * np.pi), rng.uniform(20, 120) * scale
            nx, ny = x + length * np.cos(ang), y + length * np.sin(ang)
            cv2.line(mask, (int(x), int(y)), (int(nx), int(ny)), 1, thick)
            x, y = float(np.clip(nx, 0, width - 1)), float(np.clip(ny, 0, height - 1))
    return mask.astype(bool)


def _rotate(img, angle_deg, interp):
    import cv2
    h, w = img.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, 1.0)
    return cv2.warpAffine(img, M, (w, h), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def augment(rgb: np.ndarray, sparse: np.ndarray, gt: np.ndarray, K: np.ndarray,
            rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()):
    """Training augmentation of one sample.

    rgb (H,W,3) float32 [0,1]; sparse, gt (H,W) float32 metres; K (4,) fx, fy, cx, cy.
    Returns (rgb, sparse, gt, K) of the same shapes; a flip mirrors cx.
    """
    import cv2
    h, w = sparse.shape
    K = np.array(K, np.float64)
    if rng.random() < cfg.flip_p:
        rgb, sparse, gt = rgb[:, ::-1], sparse[:, ::-1], gt[:, ::-1]
        K[2] = (w - 1) - K[2]
    angle = rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)
    rgb = _rotate(np.ascontiguousarray(rgb, np.float32), angle, cv2.INTER_NEAREST)
    sparse = _rotate(np.ascontiguousarray(sparse, np.float32), angle, cv2.INTER_NEAREST)
    gt = _rotate(np.ascontiguousarray(gt, np.float32), angle, cv2.INTER_NEAREST)
    rgb = color_jitter(rgb, rng, cfg)
    if rng.random() < cfg.depth_noise_p:
        sparse = sparse * rng.normal(1.0, cfg.depth_noise_sigma, sparse.shape).astype(np.float32)
    if rng.random() < cfg.hole_p:
        sparse = np.where(free_form_mask(h, w, rng), 0.0, sparse).astype(np.float32)
    return rgb, np.maximum(sparse, 0).astype(np.float32), gt, K
