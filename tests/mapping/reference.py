"""Plain-python OctoMap semantics (float64 loops, dict voxels) that the jitted kernels are checked
against: computeRayKeys' voxel walk, insertPointCloud's per-scan sets (occupied wins over free,
rays cut at max_range) and the clamped log-odds update."""

from __future__ import annotations

import math

import numpy as np


def key_of(p, voxel):
    return tuple(int(math.floor(float(c) / voxel)) for c in p)


def walk(origin, end, voxel):
    """Keys the segment origin -> end crosses: origin's first, end's excluded (OctoMap's loop)."""
    k0, k1 = key_of(origin, voxel), key_of(end, voxel)
    if k0 == k1:
        return []
    o = [float(c) for c in origin]
    diff = [float(end[i]) - o[i] for i in range(3)]
    length = math.sqrt(sum(c * c for c in diff))
    d = [c / length for c in diff]
    key = list(k0)
    step, t_max, t_delta = [0] * 3, [math.inf] * 3, [math.inf] * 3
    for i in range(3):
        step[i] = (d[i] > 0) - (d[i] < 0)
        if step[i]:
            border = (key[i] + 0.5) * voxel + step[i] * 0.5 * voxel
            t_max[i] = (border - o[i]) / d[i]
            t_delta[i] = voxel / abs(d[i])
    out = [tuple(key)]
    while True:
        if t_max[0] < t_max[1]:
            dim = 0 if t_max[0] < t_max[2] else 2
        else:
            dim = 1 if t_max[1] < t_max[2] else 2
        key[dim] += step[dim]
        t_max[dim] += t_delta[dim]
        if tuple(key) == k1 or min(t_max) > length:
            return out
        out.append(tuple(key))


def scan_update(origin, points, voxel, max_range):
    """(free keys, occupied keys) of one scan, occupied removed from free."""
    free, occ = set(), set()
    o = np.asarray(origin, np.float64)
    for p in np.asarray(points, np.float64):
        dist = float(np.linalg.norm(p - o))
        if dist <= max_range:
            free.update(walk(o, p, voxel))
            occ.add(key_of(p, voxel))
        else:
            free.update(walk(o, o + (p - o) / dist * max_range, voxel))
    return free - occ, occ


def insert_scans(scans, voxel, max_range, p_hit=0.7, p_miss=0.4, clamp=(0.12, 0.97)):
    """{key: log-odds} after the scans [(origin, points)] in order."""
    lh, lm = math.log(p_hit / (1 - p_hit)), math.log(p_miss / (1 - p_miss))
    lo, hi = (math.log(c / (1 - c)) for c in clamp)
    voxels: dict = {}
    for origin, points in scans:
        free, occ = scan_update(origin, points, voxel, max_range)
        for k in free:
            voxels[k] = min(max(voxels.get(k, 0.0) + lm, lo), hi)
        for k in occ:
            voxels[k] = min(max(voxels.get(k, 0.0) + lh, lo), hi)
    return voxels
