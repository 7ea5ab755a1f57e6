"""Procedural large-scale scenes made of axis-aligned boxes, and their vectorised ray caster.

World frame: x, y horizontal, z up, metres. Every solid (floor slab, wall, pillar, step, box,
pole, window pane) is an axis-aligned box with one material, which keeps ray casting a cheap
slab test vectorised over rays (one numpy pass per box) while still giving 20-40 m halls,
long corridors, stairs and open courtyards.

Materials carry what the renderer and the ToF simulator need: an albedo colour and texture,
a near-infrared reflectivity (how far a ToF sees on it) and a specularity (glossy surfaces
bounce the ToF light away and show highlights in RGB).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tofjax.errors import ConfigError

# name, albedo rgb in [0,1], texture kind, texture scale (m), IR reflectivity, specularity
MATERIALS = (
    ("concrete", (0.55, 0.55, 0.53), "noise", 0.5, 0.60, 0.10),
    ("white_paint", (0.86, 0.85, 0.80), "noise", 1.5, 0.85, 0.05),
    ("ceiling_tile", (0.80, 0.80, 0.78), "tiles", 0.6, 0.80, 0.02),
    ("dark_wood", (0.35, 0.22, 0.12), "stripes", 0.08, 0.25, 0.30),
    ("black_rubber", (0.08, 0.08, 0.09), "noise", 0.3, 0.06, 0.15),
    ("polished_metal", (0.60, 0.62, 0.65), "noise", 0.2, 0.30, 0.90),
    ("glass", (0.25, 0.35, 0.40), "tiles", 1.2, 0.04, 0.95),
    ("cardboard", (0.62, 0.46, 0.28), "checker", 0.25, 0.70, 0.05),
    ("brick", (0.58, 0.25, 0.18), "bricks", 0.25, 0.50, 0.05),
    ("pavement", (0.40, 0.40, 0.42), "tiles", 0.5, 0.35, 0.05),
    ("grass", (0.22, 0.45, 0.15), "noise", 0.1, 0.45, 0.02),
    ("painted_pillar", (0.70, 0.55, 0.30), "checker", 0.4, 0.60, 0.20),
    ("carpet", (0.30, 0.32, 0.45), "noise", 0.05, 0.35, 0.02),
    ("poster", (0.80, 0.30, 0.30), "checker", 0.12, 0.70, 0.10),
)
MATERIAL_NAMES = tuple(m[0] for m in MATERIALS)
MATERIAL_ALBEDO = np.array([m[1] for m in MATERIALS], np.float32)          # (NM,3)
MATERIAL_TEXTURE = tuple(m[2] for m in MATERIALS)
MATERIAL_TEX_SCALE = np.array([m[3] for m in MATERIALS], np.float32)       # (NM,) metres
MATERIAL_IR = np.array([m[4] for m in MATERIALS], np.float32)              # (NM,) in [0,1]
MATERIAL_SPECULAR = np.array([m[5] for m in MATERIALS], np.float32)        # (NM,) in [0,1]
MAT = {name: i for i, name in enumerate(MATERIAL_NAMES)}

SCENE_KINDS = ("corridor", "hall", "stairs", "courtyard")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A set of axis-aligned boxes plus a free-space camera path.

    box_min, box_max: (B,3) float64 corners, metres. box_material: (B,) int32 into MATERIALS.
    box_tint: (B,3) float32 multiplicative colour variation per box. path: (P,3) waypoints of
    camera positions in free space (metres); closed: whether the path is a loop.
    sky: whether misses are open sky (outdoor) rather than nothing.
    """

    kind: str
    seed: int
    box_min: np.ndarray
    box_max: np.ndarray
    box_material: np.ndarray
    box_tint: np.ndarray
    path: np.ndarray
    closed: bool
    sky: bool

    def raycast(self, origins: np.ndarray, directions: np.ndarray):
        """First hit of each ray. origins, directions: (M,3) metres (directions need not be unit).

        Returns t (M,) float32 ray parameter (metres for unit directions), inf on miss;
        material_id (M,) int32, -1 on miss; normal (M,3) float32 unit outward normal, 0 on miss.
        """
        t, mat, normal, _ = self.raycast_full(origins, directions)
        return t, mat, normal

    def raycast_full(self, origins: np.ndarray, directions: np.ndarray):
        """`raycast` plus the index of the box hit (M,) int32, -1 on miss."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"raycast: origins {o.shape} and directions {d.shape} differ")
        m = d.shape[0]
        # A zero direction component would give inf/nan slabs; a tiny value keeps the
        # arithmetic finite and still never hits the parallel faces.
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        # Per-axis contiguous 1-D arrays: numpy reductions over a trailing axis of 3 are
        # several times slower than elementwise min/max of three vectors.
        inv = [(1.0 / d[:, k]).astype(np.float32) for k in range(3)]
        same_origin = bool(np.all(o == o[:1])) if m else True
        org = [np.float32(o[0, k]) if same_origin else o[:, k].astype(np.float32) for k in range(3)]
        best = np.full(m, np.inf, np.float32)
        box_id = np.full(m, -1, np.int32)
        axis = np.zeros(m, np.int8)
        eps = np.float32(1e-4)
        lo_all = self.box_min.astype(np.float32)
        hi_all = self.box_max.astype(np.float32)
        for b in range(lo_all.shape[0]):
            near, far = [], []
            for k in range(3):
                t1 = (lo_all[b, k] - org[k]) * inv[k]
                t2 = (hi_all[b, k] - org[k]) * inv[k]
                near.append(np.minimum(t1, t2))
                far.append(np.maximum(t1, t2, out=t1))
            tnear = np.maximum(np.maximum(near[0], near[1]), near[2])
            tfar = np.minimum(np.minimum(far[0], far[1]), far[2])
            hit = (tnear <= tfar) & (tnear > eps) & (tnear < best)
            idx = np.flatnonzero(hit)
            if idx.size == 0:
                continue
            best[idx] = tnear[idx]
            box_id[idx] = b
            # The entry face lies on the axis whose slab was entered last.
            tn = tnear[idx]
            axis[idx] = np.where(near[0][idx] == tn, 0, np.where(near[1][idx] == tn, 1, 2))
        hit = box_id >= 0
        mat = np.where(hit, self.box_material[np.maximum(box_id, 0)], -1).astype(np.int32)
        normal = np.zeros((m, 3), np.float32)
        hi_idx = np.nonzero(hit)[0]
        ax = axis[hi_idx]
        # Entering a box through the face on the axis of the latest slab entry: the outward
        # normal opposes the ray there.
        normal[hi_idx, ax] = -np.sign(d[hi_idx, ax]).astype(np.float32)
        return best, mat, normal, box_id


class _Boxes:
    """Collects boxes while a builder runs; keeps obstacles out of a clearance around the path."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.lo, self.hi, self.mat, self.tint = [], [], [], []
        self.path = None
        self.closed = False   # whether the path is a loop
        self.clearance = 0.0

    def add(self, lo, hi, material: str, tint: float = 0.15, check_path: bool = False) -> bool:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if check_path and self.path is not None and _near_path(lo, hi, self.path, self.closed,
                                                               self.clearance):
            return False
        self.lo.append(lo)
        self.hi.append(hi)
        self.mat.append(MAT[material])
        self.tint.append(1.0 + self.rng.uniform(-tint, tint, 3))
        return True

    def shell(self, lo, hi, floor: str, wall: str, ceiling: str | None, t: float = 0.3):
        """Floor, four walls and (optionally) ceiling of a room spanning lo..hi, walls t thick."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        self.add((x0 - t, y0 - t, z0 - t), (x1 + t, y1 + t, z0), floor, 0.05)
        if ceiling is not None:
            self.add((x0 - t, y0 - t, z1), (x1 + t, y1 + t, z1 + t), ceiling, 0.05)
        self.add((x0 - t, y0 - t, z0), (x1 + t, y0, z1), wall)
        self.add((x0 - t, y1, z0), (x1 + t, y1 + t, z1), wall)
        self.add((x0 - t, y0, z0), (x0, y1, z1), wall)
        self.add((x1, y0, z0), (x1 + t, y1, z1), wall)

    def build(self, kind: str, seed: int, closed: bool, sky: bool) -> Scene:
        return Scene(kind, seed, np.array(self.lo), np.array(self.hi), np.array(self.mat, np.int32),
                     np.array(self.tint, np.float32), np.asarray(self.path, float), closed, sky)


def smooth_path(path: np.ndarray, closed: bool) -> np.ndarray:
    """Chaikin corner cutting: rounds the waypoint polyline into the curve the camera follows."""
    p = np.asarray(path, float)
    for _ in range(4):
        q = p if not closed else np.concatenate([p, p[1:2]])
        a, b = q[:-1], q[1:]
        mid = np.stack([0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b], axis=1).reshape(-1, 3)
        p = mid if closed else np.concatenate([p[:1], mid, p[-1:]])
    return p


def _near_path(lo, hi, path, closed, clearance) -> bool:
    """Whether the box (grown by clearance) overlaps, in the xy plane, the smoothed curve the
    camera actually follows (corner cutting moves it off the waypoint polyline), sampled at a
    quarter of the clearance so that no thin pole slips between two samples."""
    curve = smooth_path(path, closed)
    step = max(clearance / 4.0, 0.02)
    pts = [curve[-1:]]
    for a, b in zip(curve[:-1], curve[1:]):
        n = int(np.ceil(np.linalg.norm(b - a) / step)) + 1
        pts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    pts = np.concatenate(pts)
    inside = np.all((pts[:, :2] > lo[:2] - clearance) & (pts[:, :2] < hi[:2] + clearance), axis=1)
    return bool(inside.any())


def _clutter(bx: _Boxes, x_range, y_range, count: int, floor_z: float = 0.0):
    """Cardboard boxes, stacks, dark crates and metal poles scattered away from the path."""
    rng = bx.rng
    for _ in range(count):
        x, y = rng.uniform(*x_range), rng.uniform(*y_range)
        kind = rng.choice(["box", "stack", "crate", "pole"], p=[0.4, 0.2, 0.2, 0.2])
        if kind == "pole":
            r = rng.uniform(0.04, 0.1)
            bx.add((x - r, y - r, floor_z), (x + r, y + r, floor_z + rng.uniform(1.0, 3.0)),
                   "polished_metal", check_path=True)
            continue
        sx, sy = rng.uniform(0.3, 1.2, 2)
        h = rng.uniform(0.3, 1.0) * (2.5 if kind == "stack" else 1.0)
        bx.add((x, y, floor_z), (x + sx, y + sy, floor_z + h),
               "cardboard" if kind != "crate" else rng.choice(["dark_wood", "black_rubber"]),
               check_path=True)


def _corridor(rng) -> _Boxes:
    bx = _Boxes(rng)
    length, width, height = rng.uniform(45, 60), rng.uniform(2.2, 3.5), rng.uniform(2.6, 3.2)
    bx.shell((0, 0, 0), (length, width, height), rng.choice(["concrete", "carpet"]),
             "white_paint", "ceiling_tile")
    yc = width / 2
    bx.path, bx.clearance = np.array([[1.5, yc, 1.3], [length * 0.6, yc, 1.3]]), 0.5
    x = rng.uniform(1, 4)
    while x < length - 2:   # pilasters, doors and posters alternate along both walls
        side = rng.integers(2)
        y0, y1 = (0.0, 0.25) if side == 0 else (width - 0.25, width)
        what = rng.choice(["pilaster", "door", "poster", "window"])
        if what == "pilaster":
            bx.add((x, y0, 0), (x + 0.35, y1, height), "painted_pillar")
        elif what == "door":
            yd = (0.0, 0.05) if side == 0 else (width - 0.05, width)
            bx.add((x, yd[0], 0), (x + 0.9, yd[1], 2.1), "dark_wood")
        elif what == "window":
            yd = (0.0, 0.03) if side == 0 else (width - 0.03, width)
            bx.add((x, yd[0], 0.9), (x + 1.5, yd[1], 2.2), "glass")
        else:
            yd = (0.0, 0.02) if side == 0 else (width - 0.02, width)
            bx.add((x, yd[0], 1.1), (x + 0.7, yd[1], 2.0), "poster", tint=0.6)
        x += rng.uniform(1.5, 5.0)
    _clutter(bx, (1, length - 2), (0.3, width - 1.0), int(rng.integers(4, 10)))
    return bx


def _hall(rng) -> _Boxes:
    bx = _Boxes(rng)
    lx, ly, h = rng.uniform(25, 40), rng.uniform(18, 30), rng.uniform(6, 10)
    bx.shell((0, 0, 0), (lx, ly, h), "concrete", rng.choice(["white_paint", "brick"]), "ceiling_tile")
    sp = rng.uniform(6, 8)
    ya = sp * (int(ly / sp) // 2) + sp / 2   # an aisle between two pillar rows
    bx.path, bx.clearance = np.array([[2, ya, 1.3], [lx * 0.55, ya, 1.3], [lx * 0.55, ya - sp * 0.4, 1.3]]), 0.8
    for px in np.arange(sp, lx - 1, sp):
        for py in np.arange(sp, ly - 1, sp):
            bx.add((px - 0.3, py - 0.3, 0), (px + 0.3, py + 0.3, h), "painted_pillar", check_path=True)
    for x in np.arange(2, lx - 2, rng.uniform(3, 6)):   # windows on one long wall, posters on the other
        bx.add((x, 0, 2), (x + 2, 0.04, 4), "glass")
        bx.add((x + 1, ly - 0.03, 1.2), (x + 1.8, ly, 2.2), "poster", tint=0.6)
    _clutter(bx, (1, lx - 2), (1, ly - 2), int(rng.integers(15, 30)))
    return bx


def _stairs(rng) -> _Boxes:
    bx = _Boxes(rng)
    lx, ly, h = rng.uniform(25, 35), rng.uniform(8, 14), rng.uniform(7, 9)
    bx.shell((0, 0, 0), (lx, ly, h), "concrete", "white_paint", "ceiling_tile")
    n, rise, run, w = int(rng.integers(12, 18)), rng.uniform(0.15, 0.19), rng.uniform(0.28, 0.32), 3.0
    x0, y0 = rng.uniform(8, 12), ly / 2 - w / 2
    for i in range(n):   # solid steps: each box runs from its tread to the landing
        bx.add((x0 + i * run, y0, 0), (x0 + n * run, y0 + w, (i + 1) * rise),
               "dark_wood" if i % 2 else "carpet", tint=0.05)
    top = n * rise
    bx.add((x0 + n * run, 0, 0), (lx, ly, top), "concrete")               # mezzanine floor
    bx.add((x0, y0 - 0.06, top), (x0 + n * run, y0, top + 1.0), "polished_metal")  # railing
    z = 1.3
    bx.path = np.array([[2, ly / 2, z], [x0 - 0.5, ly / 2, z], [x0 + n * run + 0.5, ly / 2, z + top],
                        [lx - 4, ly / 2, z + top]])
    bx.clearance = 0.6
    _clutter(bx, (1, x0 - 1), (0.5, ly - 1.5), int(rng.integers(3, 8)))
    _clutter(bx, (x0 + n * run + 1, lx - 2), (0.5, ly - 1.5), int(rng.integers(3, 8)), floor_z=top)
    return bx


def _courtyard(rng) -> _Boxes:
    bx = _Boxes(rng)
    lx, ly = rng.uniform(30, 45), rng.uniform(25, 40)
    bx.add((-30, -30, -0.3), (lx + 30, ly + 30, 0), "pavement", 0.05)
    for _ in range(int(rng.integers(2, 5))):   # lawns, raised a little to avoid coplanar faces
        gx, gy = rng.uniform(2, lx - 8), rng.uniform(2, ly - 8)
        bx.add((gx, gy, 0), (gx + rng.uniform(3, 7), gy + rng.uniform(3, 7), 0.03), "grass", 0.1)
    # Buildings on the four sides with a gap on one, facades with window panes.
    for side in range(4):
        depth, hgt = rng.uniform(6, 12), rng.uniform(8, 20)
        mat = rng.choice(["brick", "concrete", "white_paint"])
        if side == 0:
            lo, hi = (-depth, -depth, 0), (lx + depth, 0, hgt)
        elif side == 1:
            lo, hi = (-depth, ly, 0), (lx * 0.6, ly + depth, hgt)
        elif side == 2:
            lo, hi = (-depth, 0, 0), (0, ly, hgt)
        else:
            lo, hi = (lx, 0, 0), (lx + depth, ly, hgt)
        bx.add(lo, hi, mat)
        for k in range(int(rng.integers(4, 10))):
            wz = rng.uniform(1, hgt - 2)
            if side in (0, 1):
                wx = rng.uniform(lo[0] + 1, hi[0] - 2)
                yy = (0, 0.05) if side == 0 else (ly - 0.05, ly)
                bx.add((wx, yy[0], wz), (wx + 1.2, yy[1], wz + 1.5), "glass")
            else:
                wy = rng.uniform(1, ly - 2)
                xx = (-0.05, 0) if side == 2 else (lx, lx + 0.05)
                bx.add((xx[0], wy, wz), (xx[1], wy + 1.2, wz + 1.5), "glass")
    bx.path = np.array([[4, 4, 1.3], [lx - 5, 5, 1.3], [lx - 6, ly - 5, 1.3], [5, ly - 6, 1.3], [4, 4, 1.3]])
    bx.closed, bx.clearance = True, 1.0
    for _ in range(int(rng.integers(4, 10))):   # lamp posts and benches
        x, y = rng.uniform(1, lx - 1), rng.uniform(1, ly - 1)
        bx.add((x - 0.08, y - 0.08, 0), (x + 0.08, y + 0.08, 4.0), "black_rubber", check_path=True)
    _clutter(bx, (1, lx - 2), (1, ly - 2), int(rng.integers(6, 14)))
    return bx


_BUILDERS = {"corridor": _corridor, "hall": _hall, "stairs": _stairs, "courtyard": _courtyard}


def make_scene(kind: str, seed: int) -> Scene:
    """Procedural scene of the given kind (one of SCENE_KINDS); the same seed gives the same scene."""
    if kind not in _BUILDERS:
        raise ConfigError(f"make_scene: unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
    rng = np.random.default_rng([int(seed), SCENE_KINDS.index(kind)])
    boxes = _BUILDERS[kind](rng)
    return boxes.build(kind, int(seed), closed=boxes.closed, sky=kind == "courtyard")
