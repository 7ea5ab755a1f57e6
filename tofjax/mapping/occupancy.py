"""Log-odds occupancy mapping over a bounded voxel volume, as pure jittable functions.

The update is OctoMap's (`OccupancyOcTreeBase::insertPointCloud`, `computeUpdate`) on a dense
grid: for each measured point p seen from the sensor origin o,
- |p - o| <= max_range: the voxels the segment o -> p crosses are free (o's voxel included, p's
  excluded, Amanatides & Woo's 3-D DDA, ties broken as OctoMap does), p's voxel is occupied;
- |p - o| > max_range: the voxels of o -> o + max_range * (p - o) / |p - o| are free, nothing is
  occupied (the ray is cut there);
- a pixel without depth (0, NaN, inf) casts no ray;
- within one scan each voxel is updated once, and occupied wins over free: a voxel hit by one
  ray and crossed by another gets the hit update only.
Each update adds log(p_hit / (1 - p_hit)) (occupied) or log(p_miss / (1 - p_miss)) (free) to
the voxel's log-odds and clamps the sum to [logit(clamp_min), logit(clamp_max)]. A voxel is
occupied when it was observed and its log-odds >= logit(occupied_threshold), free when observed
and below, unknown when never updated.

Units: metres for coordinates, ranges and voxel sizes; voxel keys are integers
floor(coordinate / voxel), as OctoMap's (without its 2^15 offset), so a grid whose origin is a
multiple of the voxel size has the same voxel boundaries as an OcTree at that resolution. Grid
indices are keys minus the grid's origin key. World frame: whatever frame the poses are in
(camera-to-world 4x4, OpenCV camera axes: x right, y down, z forward); depth is z-depth.
Arithmetic is float32 (OctoMap uses double): rays passing within ~1e-6 m of a voxel corner may
take the other of two equally valid voxels.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.errors import ConfigError

UNSEEN, FREE, OCCUPIED = 0, 1, 2   # per-scan update codes (and the state maps of `classify`)


@dataclasses.dataclass(frozen=True)
class MapParams:
    """Sensor model and limits; OctoMap's defaults (its clamping is 0.1192 / 0.971).

    p_hit, p_miss: probabilities of an occupied / free update; clamp_min, clamp_max: log-odds
    clamping as probabilities; occupied_threshold: probability at or above which an observed voxel
    counts as occupied; max_range: metres, rays cut there; stride: every stride-th pixel in both
    directions (from pixel (0, 0)) casts a ray.
    """

    p_hit: float = 0.7
    p_miss: float = 0.4
    clamp_min: float = 0.12
    clamp_max: float = 0.97
    occupied_threshold: float = 0.5
    max_range: float = 15.0
    stride: int = 4

    def __post_init__(self):
        for name in ("p_hit", "p_miss", "clamp_min", "clamp_max", "occupied_threshold"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ConfigError(f"map params: {name}={v} must be a probability strictly between 0 and 1")
        if not self.p_hit > 0.5 > self.p_miss:
            raise ConfigError(f"map params: need p_hit > 0.5 > p_miss, got p_hit={self.p_hit} p_miss={self.p_miss}")
        if not self.clamp_min < self.occupied_threshold <= self.clamp_max:
            raise ConfigError(f"map params: need clamp_min < occupied_threshold <= clamp_max, got {self.clamp_min}, "
                             f"{self.occupied_threshold}, {self.clamp_max}")
        if not (self.max_range > 0 and math.isfinite(self.max_range)):
            raise ConfigError(f"map params: max_range={self.max_range} must be a positive number of metres")
        if int(self.stride) != self.stride or self.stride < 1:
            raise ConfigError(f"map params: stride={self.stride} must be a positive integer")


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A bounded axis-aligned volume of cubic voxels.

    voxel: edge length, metres. origin_key: (3,) integer key of the voxel at index (0, 0, 0), i.e.
    the volume's minimum corner is origin_key * voxel metres. shape: (nx, ny, nz) voxels.
    """

    voxel: float
    origin_key: tuple
    shape: tuple

    def __post_init__(self):
        if not (self.voxel > 0 and math.isfinite(self.voxel)):
            raise ConfigError(f"grid: voxel={self.voxel} must be a positive number of metres")
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ConfigError(f"grid: shape {self.shape} must be three positive voxel counts")

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def lower(self) -> np.ndarray:
        """(3,) minimum corner, metres."""
        return np.asarray(self.origin_key, np.float64) * self.voxel

    @property
    def upper(self) -> np.ndarray:
        """(3,) maximum corner, metres."""
        return (np.asarray(self.origin_key, np.float64) + np.asarray(self.shape)) * self.voxel

    def centers(self, axis: int) -> np.ndarray:
        """(shape[axis],) voxel centre coordinates along one axis, metres."""
        return (self.origin_key[axis] + np.arange(self.shape[axis]) + 0.5) * self.voxel


def grid_for_bounds(lower, upper, voxel: float = 0.1) -> GridSpec:
    """The smallest grid of `voxel` metre voxels, aligned to multiples of voxel, that covers the box
    lower..upper (each (3,) metres)."""
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    if lower.shape != (3,) or upper.shape != (3,) or not np.all(np.isfinite([lower, upper])):
        raise ConfigError(f"grid bounds must be two finite (3,) corners, got {lower} and {upper}")
    if np.any(upper <= lower):
        raise ConfigError(f"grid bounds: upper {upper} must exceed lower {lower} on every axis")
    lo = np.floor(lower / voxel).astype(np.int64)
    hi = np.ceil(upper / voxel).astype(np.int64)
    return GridSpec(float(voxel), tuple(int(v) for v in lo), tuple(int(v) for v in np.maximum(hi - lo, 1)))


class OccupancyGrid(NamedTuple):
    """log_odds (nx,ny,nz) float32; observed (nx,ny,nz) bool (updated at least once)."""

    log_odds: jax.Array
    observed: jax.Array


def empty_grid(spec: GridSpec) -> OccupancyGrid:
    return OccupancyGrid(jnp.zeros(spec.shape, jnp.float32), jnp.zeros(spec.shape, bool))


def max_ray_steps(spec: GridSpec, params: MapParams) -> int:
    """DDA steps that cover any ray of length <= max_range: a segment of length L crosses at most
    sqrt(3) L / voxel + 3 voxels."""
    return int(math.ceil(math.sqrt(3.0) * params.max_range / spec.voxel)) + 3


def depth_rays(depth, K, cam_to_world, stride: int):
    """Back-project every stride-th pixel into world-frame rays.

    depth: (H,W) z-depth metres, <= 0 or non-finite = no measurement. K: (4,) fx, fy, cx, cy pixels.
    cam_to_world: (4,4). Returns origin (3,) metres, points (R,3) metres (R = ceil(H/s) * ceil(W/s)),
    valid (R,) bool.
    """
    depth = jnp.asarray(depth, jnp.float32)[::stride, ::stride]
    K = jnp.asarray(K, jnp.float32)
    pose = jnp.asarray(cam_to_world, jnp.float32)
    h, w = depth.shape
    v = jnp.arange(h, dtype=jnp.float32)[:, None] * stride
    u = jnp.arange(w, dtype=jnp.float32)[None, :] * stride
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0.0)
    x = (u - K[2]) / K[0] * z
    y = (v - K[3]) / K[1] * z
    cam = jnp.stack([x, y, z], axis=-1).reshape(-1, 3)
    points = cam @ pose[:3, :3].T + pose[:3, 3]
    return pose[:3, 3], points, valid.reshape(-1)


def voxel_keys(x, voxel: float):
    """floor(x / voxel) as int32 for float32 coordinates x (any shape), metres.

    x * (1 / voxel) alone rounds: float32(-0.3) * 10 gives -3.0, but the float32 -0.3 is
    -0.30000001 and lies in voxel -4 (OctoMap, computing in double, says so too). One comparison
    with the voxel's lower face in each direction puts such coordinates back in their voxel.
    """
    x = jnp.asarray(x, jnp.float32)
    res = jnp.float32(voxel)
    k = jnp.floor(x * jnp.float32(1.0 / voxel))
    k = jnp.where(k * res > x, k - 1, jnp.where((k + 1) * res <= x, k + 1, k))
    return k.astype(jnp.int32)


def origin_voxel_key(cam_to_world, voxel: float) -> np.ndarray:
    """(3,) int32 key of the camera centre of a (4,4) pose, computed on the host in float64 from the
    float32 centre the kernels see: exact where float32 cannot tell (a centre at z = -0.3 m)."""
    c = np.asarray(np.asarray(cam_to_world)[:3, 3], np.float32).astype(np.float64)
    return np.floor(c / voxel).astype(np.int32)


def ray_voxels(origin, ends, spec: GridSpec, num_steps: int, origin_key=None):
    """Voxels crossed by the segments origin -> ends[i], OctoMap's computeRayKeys, vectorised.

    origin: (3,) metres; ends: (R,3) metres. Returns flat grid indices (num_steps, R) int32, one voxel
    per DDA step: the origin's voxel first, the end voxel never; `spec.size` (an out-of-range
    index, dropped by scatters with mode="drop") where a step has no voxel, the voxel lies outside
    the grid, or the segment starts and ends in one voxel. A segment needs at most
    max_ray_steps() steps; later voxels are cut off. origin_key: (3,) int32 key of the origin
    when known more exactly than float32 can compute it (`origin_voxel_key`).
    """
    res = jnp.float32(spec.voxel)
    big = jnp.float32(np.finfo(np.float32).max)
    o = jnp.asarray(origin, jnp.float32)
    e = jnp.asarray(ends, jnp.float32)
    key0 = voxel_keys(o, spec.voxel) if origin_key is None else jnp.asarray(origin_key, jnp.int32)
    diff = [e[:, a] - o[a] for a in range(3)]                         # per-axis (R,) vectors: XLA:CPU
    length = jnp.sqrt(diff[0] ** 2 + diff[1] ** 2 + diff[2] ** 2)     # is slow on trailing axes of 3
    scale = 1.0 / jnp.maximum(length, 1e-30)
    key_end, step, t_max, t_delta = [], [], [], []
    for a in range(3):
        d = diff[a] * scale
        st = jnp.sign(d).astype(jnp.int32)
        safe = jnp.where(st != 0, d, 1.0)
        border = (key0[a].astype(jnp.float32) + 0.5) * res + st.astype(jnp.float32) * (0.5 * res)
        key_end.append(voxel_keys(e[:, a], spec.voxel))
        step.append(st)
        t_max.append(jnp.where(st != 0, (border - o[a]) / safe, big))
        t_delta.append(jnp.where(st != 0, res / jnp.abs(safe), big))
    same = (key_end[0] == key0[0]) & (key_end[1] == key0[1]) & (key_end[2] == key0[2])
    shape, lo = spec.shape, spec.origin_key

    def flat(k, ok):
        g = [k[a] - lo[a] for a in range(3)]
        inside = ok
        for a in range(3):
            inside = inside & (g[a] >= 0) & (g[a] < shape[a])
        return jnp.where(inside, (g[0] * shape[1] + g[1]) * shape[2] + g[2], spec.size).astype(jnp.int32)

    key = [jnp.broadcast_to(key0[a], e.shape[:1]) for a in range(3)]
    first = flat(key, ~same)

    def body(carry, _):
        kx, ky, kz, tx, ty, tz, done = carry
        # OctoMap's choice of axis: strict comparisons, ties go to the later axis.
        mx = (tx < ty) & (tx < tz)
        my = ~mx & (ty < tz)
        mz = ~mx & ~my
        kx, ky, kz = kx + jnp.where(mx, step[0], 0), ky + jnp.where(my, step[1], 0), kz + jnp.where(mz, step[2], 0)
        tx, ty, tz = tx + jnp.where(mx, t_delta[0], 0.0), ty + jnp.where(my, t_delta[1], 0.0), \
            tz + jnp.where(mz, t_delta[2], 0.0)
        reached = ((kx == key_end[0]) & (ky == key_end[1]) & (kz == key_end[2])) | \
            (jnp.minimum(jnp.minimum(tx, ty), tz) > length)
        emit = ~done & ~reached
        return (kx, ky, kz, tx, ty, tz, done | reached), flat((kx, ky, kz), emit)

    _, rest = jax.lax.scan(body, (*key, *t_max, same), None, length=num_steps - 1)
    return jnp.concatenate([first[None], rest], axis=0)


def scan_codes(origin, points, valid, spec: GridSpec, params: MapParams, origin_key=None):
    """Per-voxel update of one scan: (nx*ny*nz,) uint8, UNSEEN / FREE / OCCUPIED (occupied wins).

    origin (3,), points (R,3) metres, valid (R,) bool. Points beyond max_range from the origin give
    free voxels up to max_range and no hit.
    """
    o = jnp.asarray(origin, jnp.float32)
    p = jnp.asarray(points, jnp.float32)
    diff = p - o
    dist = jnp.linalg.norm(diff, axis=-1)
    inside = dist <= params.max_range
    cut = o + diff * (params.max_range / jnp.maximum(dist, 1e-30))[:, None]
    ends = jnp.where(inside[:, None], p, cut)
    free_idx = ray_voxels(o, ends, spec, max_ray_steps(spec, params), origin_key)
    free_idx = jnp.where(valid[None, :], free_idx, spec.size)
    hit_idx = point_voxels(p, spec)
    hit_idx = jnp.where(valid & inside, hit_idx, spec.size)
    # Two scatters of one value each, the hits last: "set" is "max" here, and faster on CPU.
    codes = jnp.zeros(spec.size, jnp.uint8)
    codes = codes.at[free_idx.reshape(-1)].set(jnp.uint8(FREE), mode="drop")
    return codes.at[hit_idx].set(jnp.uint8(OCCUPIED), mode="drop")


def point_voxels(points, spec: GridSpec):
    """(R,) flat grid index of the voxel holding each point (R,3) metres; spec.size outside."""
    g = voxel_keys(points, spec.voxel) - jnp.asarray(spec.origin_key, jnp.int32)
    inside = jnp.all((g >= 0) & (g < jnp.asarray(spec.shape, jnp.int32)), axis=-1)
    flat = (g[:, 0] * spec.shape[1] + g[:, 1]) * spec.shape[2] + g[:, 2]
    return jnp.where(inside, flat, spec.size).astype(jnp.int32)


def apply_codes(grid: OccupancyGrid, codes, params: MapParams) -> OccupancyGrid:
    """Add the hit / miss log-odds where codes say so, clamp, mark observed."""
    codes = codes.reshape(grid.log_odds.shape)
    delta = jnp.where(codes == OCCUPIED, jnp.float32(logit(params.p_hit)),
                      jnp.where(codes == FREE, jnp.float32(logit(params.p_miss)), jnp.float32(0.0)))
    lo, hi = jnp.float32(logit(params.clamp_min)), jnp.float32(logit(params.clamp_max))
    touched = codes != UNSEEN
    log_odds = jnp.where(touched, jnp.clip(grid.log_odds + delta, lo, hi), grid.log_odds)
    return OccupancyGrid(log_odds, grid.observed | touched)


def insert_points(grid: OccupancyGrid, origin, points, valid, spec: GridSpec, params: MapParams,
                  origin_key=None) -> OccupancyGrid:
    """One scan of world-frame points (R,3) metres seen from origin (3,) into the grid."""
    return apply_codes(grid, scan_codes(origin, points, valid, spec, params, origin_key), params)


def insert_depth(grid: OccupancyGrid, depth, K, cam_to_world, spec: GridSpec, params: MapParams,
                 origin_key=None) -> OccupancyGrid:
    """One depth map (H,W) z-depth metres with K (4,) pixels and pose (4,4) camera-to-world into the
    grid, every params.stride-th pixel. Jit with spec and params static (`make_inserter`);
    origin_key: optional (3,) int32 `origin_voxel_key(cam_to_world)`."""
    origin, points, valid = depth_rays(depth, K, cam_to_world, params.stride)
    return insert_points(grid, origin, points, valid, spec, params, origin_key)


@functools.lru_cache(maxsize=16)
def make_inserter(spec: GridSpec, params: MapParams):
    """jax.jit(insert_depth) for one grid and parameter set; the grid buffer is donated (updated
    in place). One compile per depth-map size."""
    return jax.jit(functools.partial(insert_depth, spec=spec, params=params), donate_argnums=0)


def classify(grid: OccupancyGrid, params: MapParams):
    """(nx,ny,nz) uint8: UNSEEN (0), FREE (1) or OCCUPIED (2)."""
    occ = grid.log_odds >= jnp.float32(logit(params.occupied_threshold))
    return jnp.where(grid.observed, jnp.where(occ, OCCUPIED, FREE), UNSEEN).astype(jnp.uint8)


def probability(grid: OccupancyGrid):
    """(nx,ny,nz) float32 occupancy probability, 0.5 where unknown."""
    return jax.nn.sigmoid(grid.log_odds)
