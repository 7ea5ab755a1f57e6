"""tofjax.mapping.score on a tiny box scene, against per-voxel loops."""

import numpy as np
import pytest

from tofjax.data.scenes import Scene
from tofjax.mapping import score
from tofjax.mapping.occupancy import FREE, OCCUPIED, GridSpec

SPEC = GridSpec(0.1, (-5, -5, 0), (20, 16, 8))


def _scene():
    lo = np.array([[-0.5, -0.5, 0.0], [0.2, 0.1, 0.0], [0.83, -0.27, 0.31]])
    hi = np.array([[1.5, 1.1, 0.05], [0.5, 0.3, 0.6], [0.91, 0.05, 0.42]])
    return Scene("test", 0, lo, hi, np.zeros(3, np.int32), np.ones((3, 3), np.float32), np.zeros((2, 3)),
                 False, False)


def test_solid_and_surface_voxels_against_loops():
    scene = _scene()
    solid = score.solid_voxels(scene, SPEC)
    want = np.zeros(SPEC.shape, bool)
    for idx in np.ndindex(*SPEC.shape):
        a = SPEC.lower + np.array(idx) * 0.1
        b = a + 0.1
        want[idx] = any(np.all((np.minimum(b, h) - np.maximum(a, l)) > 1e-9)
                        for l, h in zip(scene.box_min, scene.box_max))
    np.testing.assert_array_equal(solid, want)
    surf = score.surface_voxels(solid)
    for idx in zip(*np.nonzero(solid)):
        nbs = [tuple(np.add(idx, d)) for d in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
        inside = [n for n in nbs if all(0 <= n[i] < SPEC.shape[i] for i in range(3))]
        assert surf[idx] == any(not solid[n] for n in inside)
    assert not surf[~solid].any() and surf.sum() < solid.sum()


def test_score_map_perfect_shifted_and_empty():
    scene = _scene()
    solid = score.solid_voxels(scene, SPEC)
    surf = score.surface_voxels(solid)
    dist = score.distance_to_path(SPEC, surf, [[0.5, 0.5, 0.3]])
    bins = [0, 0.5, 1.0, 5.0]
    perfect = np.where(surf, OCCUPIED, FREE).astype(np.uint8)
    s = score.score_map(perfect, solid, surf, dist, 15.0, bins)
    assert s["precision"] == 1 and s["recall"] == 1 and s["iou"] == 1
    assert sum(r["surface"] for r in s["by_distance"]) == surf.sum()
    wrong = np.full(SPEC.shape, FREE, np.uint8)
    wrong[:, :, 7] = OCCUPIED             # a phantom ceiling 0.7 m up: no solid within a voxel
    s = score.score_map(wrong, solid, surf, dist, 15.0, bins)
    assert s["precision"] == 0 and s["recall"] < 0.2 and s["iou"] == 0
    half = perfect.copy()
    half[:10] = FREE                      # the voxels with x < 0.5 m unmapped
    s = score.score_map(half, solid, surf, dist, 15.0, bins)
    assert s["precision"] == 1 and 0.2 < s["recall"] < 0.9
    assert s["iou"] == pytest.approx(s["recall"])
    near = score.score_map(half, solid, surf, dist, 0.5, bins)
    assert near["surface_in_range"] < s["surface_in_range"]
