"""Synthetic LASER-ToF-like frames: scenes, smooth camera trajectories and a textured renderer.

Poses are 4x4 camera-to-world, OpenCV camera axes (x right, y down, z forward), metres.
Depth maps are z-depth along the optical axis in metres, 0 where nothing is hit or the hit
lies beyond `max_depth` (40 m, the range ToFormer predicts).
"""

from __future__ import annotations

import numpy as np

from tofjax.data.scenes import (smooth_path, MATERIAL_ALBEDO, MATERIAL_NAMES, MATERIAL_IR, MATERIAL_SPECULAR,
                                MATERIAL_TEX_SCALE, MATERIAL_TEXTURE, SCENE_KINDS, Scene, make_scene)

__all__ = ["SCENE_KINDS", "Scene", "make_scene", "camera_trajectory", "render_frame",
           "intrinsics_for_size", "pixel_rays", "look_pose", "MATERIAL_NAMES", "MATERIAL_IR",
           "MATERIAL_SPECULAR", "LASER_TOF_K", "MAX_DEPTH"]

LASER_TOF_K = np.array([536.2517, 536.3375, 323.6360, 250.8662])   # fx, fy, cx, cy at 640x480
MAX_DEPTH = 40.0


def intrinsics_for_size(height: int, width: int) -> np.ndarray:
    """(4,) float64 fx, fy, cx, cy in pixels: the LASER-ToF intrinsics scaled from 640x480."""
    sx, sy = width / 640.0, height / 480.0
    fx, fy, cx, cy = LASER_TOF_K
    return np.array([fx * sx, fy * sy, cx * sx, cy * sy])


def _k4(K) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    if K.shape != (4,):
        raise ValueError(f"intrinsics must be (4,) fx,fy,cx,cy or 3x3, got shape {K.shape}")
    return K


def pixel_rays(K, height: int, width: int) -> np.ndarray:
    """(H*W,3) float64 camera-frame ray directions with z = 1 through pixel centres (u,v integer)."""
    fx, fy, cx, cy = _k4(K)
    v, u = np.mgrid[0:height, 0:width]
    return np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(height * width)], axis=1)


def look_pose(position, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """4x4 camera-to-world pose at `position` looking along heading yaw (rad, from +x toward +y)."""
    cy_, sy_, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    fwd = np.array([cy_ * cp, sy_ * cp, sp])
    right = np.array([sy_, -cy_, 0.0])
    down = np.cross(fwd, right)
    # Roll turns right/down about the forward axis.
    cr, sr = np.cos(roll), np.sin(roll)
    right, down = cr * right + sr * down, -sr * right + cr * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, position
    return pose


def camera_trajectory(scene: Scene, num_frames: int, seed: int, step: float = 0.25) -> np.ndarray:
    """(F,4,4) float64 smooth camera-to-world poses along the scene's free-space path.

    The camera walks `step` metres per frame (less if the path is short), heading along the
    path with a slow yaw sway (+-12 deg), small pitch and roll, and a little height bob.
    """
    rng = np.random.default_rng([int(seed), 7919])
    curve = smooth_path(scene.path, scene.closed)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    travel = min(step * max(num_frames - 1, 1), 0.8 * total)
    s0 = rng.uniform(0.0, total - travel)
    s = s0 + np.linspace(0.0, travel, num_frames)
    pos = np.stack([np.interp(s, arc, curve[:, k]) for k in range(3)], axis=1)
    ahead = np.stack([np.interp(np.minimum(s + 1.0, total), arc, curve[:, k]) for k in range(3)], axis=1)
    back = np.stack([np.interp(np.maximum(s - 1.0, 0.0), arc, curve[:, k]) for k in range(3)], axis=1)
    tangent = ahead - back
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    climb = np.arctan2(tangent[:, 2], np.linalg.norm(tangent[:, :2], axis=1))
    ph = rng.uniform(0, 2 * np.pi, 4)
    w = 2 * np.pi * s / rng.uniform(6.0, 12.0)
    yaw = yaw + np.deg2rad(12) * np.sin(w + ph[0])
    pitch = 0.6 * climb + np.deg2rad(rng.uniform(-16, -6)) + np.deg2rad(3) * np.sin(0.7 * w + ph[1])
    roll = np.deg2rad(1.5) * np.sin(1.3 * w + ph[2])
    pos[:, 2] += 0.05 * np.sin(2.1 * w + ph[3])
    return np.stack([look_pose(pos[i], yaw[i], pitch[i], roll[i]) for i in range(num_frames)])


def _hash(ix, iy, salt):
    """Deterministic pseudo-random values in [0,1) per integer lattice cell."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def _value_noise(a, b, salt):
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = a - ia, b - ib
    fa, fb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)
    n00, n10 = _hash(ia, ib, salt), _hash(ia + 1, ib, salt)
    n01, n11 = _hash(ia, ib + 1, salt), _hash(ia + 1, ib + 1, salt)
    return (n00 * (1 - fa) + n10 * fa) * (1 - fb) + (n01 * (1 - fa) + n11 * fa) * fb


def _texture(kind: str, a, b, scale: float, salt: int):
    """Texture intensity in about [0,1] at surface coordinates (a,b) metres."""
    a, b = a / scale, b / scale
    fine = _value_noise(a * 4, b * 4, salt + 1)
    if kind == "noise":
        return 0.55 * _value_noise(a, b, salt) + 0.45 * fine
    if kind == "checker":
        return 0.25 + 0.5 * ((np.floor(a) + np.floor(b)) % 2) + 0.25 * fine
    if kind == "tiles":
        grout = (np.minimum(a % 1, b % 1) < 0.06)
        return np.where(grout, 0.2, 0.75 + 0.25 * _value_noise(a, b, salt))
    if kind == "bricks":
        row = np.floor(b)
        off = a + 0.5 * (row % 2)
        mortar = ((b % 1) < 0.12) | ((off / 2 % 1) < 0.06)
        return np.where(mortar, 0.9, 0.45 + 0.4 * _hash(np.floor(off / 2), row, salt))
    # stripes: wood grain along a
    return 0.5 + 0.35 * np.sin(b * 6.0 + 4.0 * _value_noise(a * 0.5, b, salt)) + 0.15 * fine


def _shade(scene: Scene, dirs_w, t, mat, normal, box, hit_pts):
    """RGB in [0,1] (M,3): textured albedo, two lights, Blinn-Phong highlights, sky for misses."""
    m = t.shape[0]
    rgb = np.zeros((m, 3), np.float32)
    hit = mat >= 0
    hi = np.nonzero(hit)[0]
    p, n, mi = hit_pts[hi], normal[hi], mat[hi]
    # Texture coordinates: the two world axes in the face plane.
    ax = np.abs(n).argmax(axis=1)
    a = np.where(ax == 0, p[:, 1], p[:, 0])
    b = np.where(ax == 2, p[:, 1], p[:, 2])
    tex = np.empty(len(hi), np.float32)
    for k in np.unique(mi):
        sel = mi == k
        tex[sel] = _texture(MATERIAL_TEXTURE[k], a[sel], b[sel], float(MATERIAL_TEX_SCALE[k]), int(k))
    albedo = MATERIAL_ALBEDO[mi] * scene.box_tint[box[hi]] * (0.55 + 0.6 * tex[:, None])
    view = -dirs_w[hi] / np.linalg.norm(dirs_w[hi], axis=1, keepdims=True)
    sun = np.array([0.4, 0.25, 0.88], np.float32)
    sun /= np.linalg.norm(sun)
    diffuse = 0.35 + 0.4 * np.clip(n @ sun, 0, 1) + 0.35 * np.abs(np.sum(n * view, axis=1))
    half = view + sun
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    spec = MATERIAL_SPECULAR[mi] * np.clip(np.sum(n * half, axis=1), 0, 1) ** 40
    dist = t[hi] * np.linalg.norm(dirs_w[hi], axis=1)
    fade = 1.0 / (1.0 + 0.01 * dist)   # mild fall-off keeps far walls darker, like a real exposure
    rgb[hi] = albedo * (diffuse * fade)[:, None] + 0.8 * spec[:, None]
    if scene.sky:
        mi_ = np.nonzero(~hit)[0]
        up = np.clip(dirs_w[mi_, 2] / np.linalg.norm(dirs_w[mi_], axis=1), 0, 1)[:, None]
        rgb[mi_] = (1 - up) * np.array([0.85, 0.9, 0.95]) + up * np.array([0.35, 0.55, 0.9])
    return rgb


def render_frame(scene: Scene, cam_to_world: np.ndarray, K, height: int, width: int,
                 max_depth: float = MAX_DEPTH) -> dict:
    """Ray-cast one frame.

    Returns dict rgb uint8 (H,W,3), depth float32 (H,W) z-depth metres (0 = no hit or beyond
    max_depth), material int32 (H,W) (-1 = no hit), normal float32 (H,W,3) world frame.
    """
    pose = np.asarray(cam_to_world, np.float64)
    rays_c = pixel_rays(K, height, width)
    dirs_w = rays_c @ pose[:3, :3].T                       # z-unit camera rays: t is z-depth
    origins = np.broadcast_to(pose[:3, 3], dirs_w.shape)
    t, mat, normal, box = scene.raycast_full(origins, dirs_w)
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
    far = depth > max_depth
    depth[far] = 0.0
    hit_pts = (pose[:3, 3] + dirs_w * np.where(np.isfinite(t), t, 0.0)[:, None]).astype(np.float32)
    rgb = _shade(scene, dirs_w.astype(np.float32), t, mat, normal, box, hit_pts)
    rgb = np.clip(rgb, 0, 1) ** (1 / 1.2)
    mat = np.where(far, -1, mat)
    return {"rgb": (rgb * 255 + 0.5).astype(np.uint8).reshape(height, width, 3),
            "depth": depth.reshape(height, width),
            "material": mat.astype(np.int32).reshape(height, width),
            "normal": normal.reshape(height, width, 3)}
