"""A PMD Flexx2-like ToF camera: 224x172 pixels, 56x44 degree field of view, reliable to ~3 m.

What makes LASER-ToF sparse maps look the way they do (paper Fig. 6), and is modelled here:
- the returned signal falls as reflectivity * cos(incidence) * illumination / range^2, so the
  usable range is ~3 m on bright matte surfaces and much shorter (or none) on dark ones;
- specular surfaces send the emitter light away unless seen almost head-on;
- the emitter's illumination and lens vignetting fall off toward the image border, so the
  patch of valid pixels is non-uniform and frays at its edge;
- range noise grows with distance (and with low signal);
- flying pixels at depth edges are removed by a neighbourhood-consistency filter, as the
  sensor's own processing does, which cuts gaps along every silhouette;
- the ToF sits a few centimetres from the RGB camera; its points are reprojected into the
  RGB image with a z-buffer (nearest point wins), leaving a sparse grid of samples there.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from tofjax.data.scenes import MATERIAL_IR, MATERIAL_SPECULAR, Scene
from tofjax.data.synthetic import pixel_rays


@dataclasses.dataclass(frozen=True)
class ToFConfig:
    """Sensor model parameters (metres, degrees, pixels)."""

    width: int = 224
    height: int = 172
    fov_deg: tuple = (56.0, 44.0)
    max_range: float = 3.0            # range reached on the reference reflectivity at normal incidence
    reference_reflectivity: float = 0.5
    hard_max_range: float = 4.0       # the sensor's unambiguous range: nothing beyond, whatever the signal
    min_range: float = 0.1
    vignetting_power: float = 2.0     # illumination ~ cos(off-axis angle)^power
    signal_jitter: float = 0.25       # log-normal per-pixel signal variation (shot noise, speckle)
    noise_base: float = 0.004         # range noise sigma = base + rel * r^2 / signal_ratio
    noise_rel: float = 0.0015
    edge_threshold: float = 0.04      # relative 3x3 depth jump that marks a flying pixel
    dropout: float = 0.02             # random invalid pixels
    translation: tuple = (0.025, -0.012, 0.004)   # ToF origin in the RGB camera frame, metres
    rotation_deg: tuple = (0.4, -0.3, 0.2)        # small misalignment about x, y, z


def tof_intrinsics(cfg: ToFConfig = ToFConfig()) -> np.ndarray:
    """(4,) fx, fy, cx, cy of the ToF sensor from its resolution and field of view."""
    fx = (cfg.width / 2) / np.tan(np.deg2rad(cfg.fov_deg[0] / 2))
    fy = (cfg.height / 2) / np.tan(np.deg2rad(cfg.fov_deg[1] / 2))
    return np.array([fx, fy, (cfg.width - 1) / 2, (cfg.height - 1) / 2])


def tof_extrinsic(cfg: ToFConfig = ToFConfig()) -> np.ndarray:
    """4x4 ToF-camera-to-RGB-camera transform."""
    rvec = np.deg2rad(np.asarray(cfg.rotation_deg, np.float64)).reshape(3, 1)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = cfg.translation
    return T


def _signal_ratio(material, cos_inc, illum, rng_m, cfg: ToFConfig):
    """Returned signal relative to what a reference surface gives at max_range (1 = threshold)."""
    ir = MATERIAL_IR[np.maximum(material, 0)]
    spec = MATERIAL_SPECULAR[np.maximum(material, 0)]
    # A glossy surface returns its diffuse part plus a mirror lobe only near normal incidence.
    # sqrt(cos): rough real surfaces return more at grazing angles than ideal Lambert.
    diffuse = ir * (1.0 - 0.85 * spec) * np.sqrt(cos_inc)
    mirror = spec * np.clip((cos_inc - 0.995) / 0.005, 0.0, 1.0)
    rho = diffuse + mirror
    return (rho * illum / cfg.reference_reflectivity) * (cfg.max_range / np.maximum(rng_m, 1e-3)) ** 2


def tof_native(scene: Scene, tof_to_world: np.ndarray, seed, cfg: ToFConfig = ToFConfig()):
    """ToF depth in its own 224x172 frame: (h,w) float32 z-depth metres, 0 = no return."""
    rng = np.random.default_rng(seed)
    Kt = tof_intrinsics(cfg)
    rays_c = pixel_rays(Kt, cfg.height, cfg.width)
    dirs = rays_c @ tof_to_world[:3, :3].T
    t, mat, normal = scene.raycast(np.broadcast_to(tof_to_world[:3, 3], dirs.shape), dirs)
    hit = np.isfinite(t)
    z = np.where(hit, t, 0.0)
    norm = np.linalg.norm(rays_c, axis=1)
    rng_m = z * norm                                   # radial range
    cos_inc = np.abs(np.sum(normal * dirs, axis=1)) / norm
    illum = (1.0 / norm) ** cfg.vignetting_power       # cos of the off-axis angle = 1/|ray|
    ratio = _signal_ratio(mat, cos_inc, illum, rng_m, cfg)
    ratio = ratio * rng.lognormal(0.0, cfg.signal_jitter, ratio.shape)
    valid = hit & (ratio > 1.0) & (rng_m > cfg.min_range) & (rng_m < cfg.hard_max_range) & (rng.random(ratio.shape) > cfg.dropout)
    sigma = cfg.noise_base + cfg.noise_rel * rng_m ** 2 / np.sqrt(np.maximum(ratio, 1e-3))
    z_noisy = z * (1.0 + rng.normal(0.0, 1.0, z.shape) * sigma / np.maximum(rng_m, 1e-3))
    depth = np.where(valid, z_noisy, 0.0).astype(np.float32).reshape(cfg.height, cfg.width)
    return _remove_flying_pixels(depth, z.reshape(cfg.height, cfg.width).astype(np.float32), cfg)


def _remove_flying_pixels(depth, clean, cfg: ToFConfig):
    """Drop pixels whose 3x3 neighbourhood (of the true surface, valid or not) spans a depth edge.

    A real pixel there mixes two surfaces and reports a depth in between; the sensor filter
    removes it. The neighbourhood includes no-return pixels (clean = 0), so edges against
    nothing are removed too.
    """
    kernel = np.ones((3, 3), np.uint8)
    big = np.where(clean > 0, clean, 1e3).astype(np.float32)
    hi = cv2.dilate(big, kernel, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(big, kernel, borderType=cv2.BORDER_REPLICATE)
    edge = (hi - lo) > cfg.edge_threshold * np.maximum(lo, 1e-3) + 0.02
    return np.where(edge, 0.0, depth).astype(np.float32)


def reproject(depth_src: np.ndarray, K_src, src_to_dst: np.ndarray, K_dst, height: int, width: int):
    """Move a depth map into another camera with a z-buffer; (height,width) float32, 0 = empty.

    depth_src (h,w) z-depth metres in the source camera; src_to_dst a 4x4 transform.
    Each source pixel lands on the nearest destination pixel; where several land, the nearest
    surface wins (z-buffer), so occluded background does not bleed through.
    """
    h, w = depth_src.shape
    ok = depth_src.ravel() > 0
    pts = pixel_rays(K_src, h, w)[ok] * depth_src.ravel()[ok, None].astype(np.float64)
    pts = pts @ src_to_dst[:3, :3].T + src_to_dst[:3, 3]
    fx, fy, cx, cy = np.asarray(K_dst, np.float64)
    z = pts[:, 2]
    front = z > 1e-3
    u = np.round(pts[front, 0] / z[front] * fx + cx).astype(np.int64)
    v = np.round(pts[front, 1] / z[front] * fy + cy).astype(np.int64)
    z = z[front]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    lin = v * width + u
    order = np.lexsort((z, lin))                       # by pixel, then nearest first
    lin, z = lin[order], z[order]
    first = np.ones(lin.shape, bool)
    first[1:] = lin[1:] != lin[:-1]
    out = np.zeros(height * width, np.float32)
    out[lin[first]] = z[first]
    return out.reshape(height, width)


def simulate_tof(scene: Scene, cam_to_world: np.ndarray, K, height: int, width: int, seed,
                 cfg: ToFConfig = ToFConfig()) -> np.ndarray:
    """ToF-only sparse depth in the RGB frame: (H,W) float32 z-depth metres, 0 = missing.

    cam_to_world is the RGB camera pose, K its (4,) intrinsics for H x W; seed anything
    numpy's default_rng accepts (e.g. [seed, sequence, frame]).
    """
    ext = tof_extrinsic(cfg)
    native = tof_native(scene, cam_to_world @ ext, seed, cfg)
    return reproject(native, tof_intrinsics(cfg), ext, K, height, width)


def tof_from_depth(depth: np.ndarray, seed, max_range: float = 1.5, dropout: float = 0.05,
                   noise_rel: float = 0.003, edge_threshold: float = 0.04) -> np.ndarray:
    """A short-range ToF from a dense depth map (same camera): range clip, edge removal, noise.

    Used for real RGB-D data (e.g. the living-room sequence), where only depth is known.
    depth (H,W) metres, 0 = invalid; returns (H,W) float32.
    """
    rng = np.random.default_rng(seed)
    d = np.asarray(depth, np.float32)
    cfg = ToFConfig(edge_threshold=edge_threshold)
    keep = (d > 0) & (d <= max_range) & (rng.random(d.shape) > dropout)
    noisy = d * (1.0 + rng.normal(0.0, noise_rel, d.shape) * (1 + d))
    out = np.where(keep, noisy, 0.0).astype(np.float32)
    return _remove_flying_pixels(out, d, cfg)
