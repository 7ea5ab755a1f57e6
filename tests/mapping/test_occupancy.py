"""tofjax.mapping.occupancy against plain python loops (tests/mapping/reference.py) and geometry."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.mapping import occupancy as occ

from .reference import insert_scans, key_of, walk

VOXEL = 0.1
SPEC = occ.GridSpec(VOXEL, (-20, -20, -10), (40, 40, 20))   # -2..2 m, -2..2 m, -1..1 m


def _unflat(i, spec):
    g = np.unravel_index(int(i), spec.shape)
    return tuple(int(a + b) for a, b in zip(g, spec.origin_key))


def _flat(key, spec):
    g = np.array(key) - spec.origin_key
    if np.any(g < 0) or np.any(g >= spec.shape):
        return spec.size
    return int(np.ravel_multi_index(tuple(g), spec.shape))


def _random_segments(rng, n):
    origin = rng.uniform(-0.3, 0.3, 3)
    d = rng.normal(size=(n, 3))
    ends = origin + d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.02, 2.0, (n, 1))
    ends[:6] = origin + np.array([[1.23, 0, 0], [0, -0.77, 0], [0, 0, 0.91], [0.5, 0.5, 0],
                                  [0.01, 0.02, 0.0], [-1.1, 0.3, -0.6]])   # axis-aligned, short, ...
    return origin, ends


def test_ray_voxels_match_python_walk():
    rng = np.random.default_rng(0)
    origin, ends = _random_segments(rng, 200)
    steps = occ.max_ray_steps(SPEC, occ.MapParams(max_range=2.0))
    got = np.asarray(jax.jit(occ.ray_voxels, static_argnums=(2, 3))(origin, ends, SPEC, steps))
    assert got.shape == (steps, 200) and got.dtype == np.int32
    for r in range(200):
        want = [_flat(k, SPEC) for k in walk(origin, ends[r], VOXEL)]   # step by step, outside: size
        assert len(want) <= steps
        assert list(got[:len(want), r]) == want, r
        assert np.all(got[len(want):, r] == SPEC.size)   # nothing after the walk ends


def test_ray_voxels_are_crossed_and_connected():
    """Independently of any DDA: every voxel emitted intersects the segment, consecutive voxels
    share a face, the first holds the origin and the last neighbours the end voxel."""
    rng = np.random.default_rng(1)
    origin, ends = _random_segments(rng, 60)
    big = occ.GridSpec(VOXEL, (-30, -30, -30), (60, 60, 60))   # holds every segment
    steps = occ.max_ray_steps(big, occ.MapParams(max_range=2.0))
    got = np.asarray(occ.ray_voxels(origin, ends, big, steps))
    for r in range(60):
        keys = [np.array(_unflat(i, big)) for i in got[:, r] if i < big.size]
        if key_of(origin, VOXEL) == key_of(ends[r], VOXEL):
            assert not keys
            continue
        assert tuple(keys[0]) == key_of(origin, VOXEL)
        d = ends[r] - origin
        for k in keys:   # slab test of the segment against the voxel's box (grown by 1e-6 m)
            lo, hi = k * VOXEL - 1e-6, (k + 1) * VOXEL + 1e-6
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - origin) / d, (hi - origin) / d
            t1 = np.where(d == 0, np.where((origin >= lo) & (origin <= hi), -np.inf, np.inf), t1)
            t2 = np.where(d == 0, np.where((origin >= lo) & (origin <= hi), np.inf, -np.inf), t2)
            assert max(np.minimum(t1, t2).max(), 0) <= min(np.maximum(t1, t2).min(), 1), (r, k)
        for a, b in zip(keys[:-1], keys[1:]):
            assert np.abs(a - b).sum() == 1
        assert np.abs(keys[-1] - np.array(key_of(ends[r], VOXEL))).sum() == 1


def _scan(rng, n, origin, max_dist):
    pts = origin + rng.normal(size=(n, 3)) * rng.uniform(0.05, max_dist, (n, 1))
    return np.clip(pts, -1.95, 0.95)


def test_insert_points_matches_python_octomap_loop():
    """Three overlapping scans: free-before-hit, occupied wins within a scan, rays cut at max_range
    (no hit beyond it), invalid points cast nothing, clamping."""
    rng = np.random.default_rng(2)
    params = occ.MapParams(max_range=1.2)
    grid = occ.empty_grid(SPEC)
    insert = jax.jit(occ.insert_points, static_argnums=(4, 5))
    scans = []
    for s in range(3):
        origin = rng.uniform(-0.2, 0.2, 3)
        pts = _scan(rng, 150, origin, 1.5)
        pts[:40] = pts[40:80]                          # repeated hits: each voxel once per scan
        valid = rng.uniform(size=150) > 0.1
        scans.append((origin, pts[valid]))
        grid = insert(grid, origin, pts, valid, SPEC, params)
    inside = lambda k: all(0 <= k[i] - SPEC.origin_key[i] < SPEC.shape[i] for i in range(3))  # noqa: E731
    want = {k: v for k, v in insert_scans(scans, VOXEL, 1.2).items() if inside(k)}
    got_obs = np.argwhere(np.asarray(grid.observed))
    got = {tuple(int(a + b) for a, b in zip(g, SPEC.origin_key)): float(grid.log_odds[tuple(g)]) for g in got_obs}
    assert set(got) == set(want)
    assert max(abs(got[k] - want[k]) for k in want) < 1e-5
    cls = np.asarray(occ.classify(grid, params))
    assert (cls == occ.OCCUPIED).sum() > 50 and (cls == occ.FREE).sum() > 500


def test_repeated_scans_clamp_at_octomap_limits():
    params = occ.MapParams(max_range=5.0)
    origin = np.array([0.05, 0.05, 0.05])
    pts = np.array([[1.05, 0.05, 0.05]])
    grid = occ.empty_grid(SPEC)
    insert = jax.jit(occ.insert_points, static_argnums=(4, 5))
    for _ in range(12):
        grid = insert(grid, origin, pts, np.array([True]), SPEC, params)
    hit = tuple(np.array(key_of(pts[0], VOXEL)) - SPEC.origin_key)
    free = tuple(np.array(key_of([0.55, 0.05, 0.05], VOXEL)) - SPEC.origin_key)
    assert float(grid.log_odds[hit]) == pytest.approx(math.log(0.97 / 0.03), abs=1e-6)
    assert float(grid.log_odds[free]) == pytest.approx(math.log(0.12 / 0.88), abs=1e-6)
    # one hit after 12 misses: from the clamp, not from -12 * 0.405
    grid = insert(grid, origin, np.array([[0.55, 0.05, 0.05]]), np.array([True]), SPEC, params)
    assert float(grid.log_odds[free]) == pytest.approx(math.log(0.12 / 0.88) + math.log(0.7 / 0.3), abs=1e-6)


def test_insert_depth_plane_backprojects_to_its_voxels():
    """A fronto-parallel plane 1.55 m ahead, camera at the origin looking along +x (world z up):
    occupied voxels lie in the x = 1.5..1.6 layer, free ones in front of it, none behind."""
    params = occ.MapParams(max_range=15.0, stride=2)
    pose = np.array([[0, 0, 1, 0.01], [-1, 0, 0, 0.02], [0, -1, 0, 0.03], [0, 0, 0, 1]], np.float64)
    depth = np.full((12, 16), 1.55, np.float32)
    depth[0, 0] = 0.0   # no return: no ray
    K = np.array([10.0, 10.0, 7.5, 5.5])
    grid = occ.make_inserter(SPEC, params)(occ.empty_grid(SPEC), depth, K, pose)
    cls = np.asarray(occ.classify(grid, params))
    xs = SPEC.centers(0)
    occ_x = xs[np.argwhere(cls == occ.OCCUPIED)[:, 0]]
    assert occ_x.size > 0 and np.allclose(occ_x, 1.55)
    assert xs[np.argwhere(cls == occ.FREE)[:, 0]].max() < 1.5
    assert not cls[xs > 1.6].any()


def test_max_range_cuts_rays_and_drops_the_hit():
    params = occ.MapParams(max_range=0.75)
    origin = np.array([0.05, 0.05, 0.05])
    grid = occ.insert_points(occ.empty_grid(SPEC), origin, np.array([[1.55, 0.05, 0.05]]),
                             np.array([True]), SPEC, params)
    cls = np.asarray(occ.classify(grid, params))
    assert not (cls == occ.OCCUPIED).any()
    observed_x = SPEC.centers(0)[np.argwhere(cls == occ.FREE)[:, 0]]
    np.testing.assert_allclose(np.sort(observed_x), np.arange(0.05, 0.75, 0.1), atol=1e-9)


def test_inserter_compiles_once_per_depth_size():
    params = occ.MapParams(max_range=2.0, stride=3)
    ins = occ.make_inserter(SPEC, params)
    K, pose = np.array([8.0, 8.0, 4.0, 3.0]), np.eye(4)
    g = occ.empty_grid(SPEC)
    for z in (0.8, 1.3, 0.0):
        g = ins(g, np.full((7, 9), z, np.float32), K, pose)
    assert ins._cache_size() == 1
    assert bool(jnp.all(jnp.isfinite(g.log_odds)))


def test_bad_params_and_bounds_raise_one_line_errors():
    with pytest.raises(ValueError, match="p_hit"):
        occ.MapParams(p_hit=1.2)
    with pytest.raises(ValueError, match="stride"):
        occ.MapParams(stride=0)
    with pytest.raises(ValueError, match="upper"):
        occ.grid_for_bounds([0, 0, 0], [1, -1, 1])
    g = occ.grid_for_bounds([-0.05, 0.0, 0.01], [1.0, 0.3, 0.29], voxel=0.1)
    assert g.origin_key == (-1, 0, 0) and g.shape == (11, 3, 3)
