"""The jitted grid against OctoMap itself (octomap-python, an optional extra; skipped without it)."""

import numpy as np
import pytest

from tofjax.mapping import occupancy as occ

octomap = pytest.importorskip("octomap")

from tofjax.mapping import octomap_check


def test_same_scans_same_voxels_as_an_octree():
    """Three depth maps of a box room (walls 1-2.6 m away, some rays beyond max_range) from three
    poses: every voxel has OctoMap's state, log-odds within float32 rounding."""
    rng = np.random.default_rng(0)
    spec = occ.GridSpec(0.1, (-30, -30, -10), (60, 60, 25))
    params = occ.MapParams(max_range=2.2, stride=2)
    ins = occ.make_inserter(spec, params)
    grid = occ.empty_grid(spec)
    tree = octomap_check.make_octree(spec, params)
    K = np.array([14.0, 14.0, 11.5, 8.5])
    for s in range(3):
        yaw = 0.7 * s + 0.3
        c, si = np.cos(yaw), np.sin(yaw)
        pose = np.eye(4)   # camera z = world (c, si, 0), camera y = world -z
        pose[:3, 0], pose[:3, 1], pose[:3, 2] = [si, -c, 0], [0, 0, -1], [c, si, 0]
        pose[:3, 3] = rng.uniform(-0.3, 0.3, 3)
        depth = rng.uniform(1.0, 2.6, (18, 24)).astype(np.float32)
        depth[rng.uniform(size=depth.shape) < 0.1] = 0
        grid = ins(grid, depth, K, pose)
        origin, pts, valid = (np.asarray(a) for a in occ.depth_rays(depth, K, pose, params.stride))
        octomap_check.insert_scan(tree, origin, pts[valid], params)
    theirs, their_lo = octomap_check.octree_states(tree, spec, params)
    ours = np.asarray(occ.classify(grid, params))
    cmp = octomap_check.compare_states(ours, theirs)
    assert cmp["observed"] > 3000 and (ours == occ.OCCUPIED).sum() > 100
    assert cmp["agree"] == cmp["observed"], cmp["confusion"]
    seen = ours > 0
    np.testing.assert_allclose(np.asarray(grid.log_odds)[seen], their_lo[seen], atol=1e-5)


def test_compare_states_counts():
    a = np.array([0, 1, 2, 2, 1, 0], np.uint8)
    b = np.array([0, 1, 2, 1, 0, 2], np.uint8)
    cmp = octomap_check.compare_states(a, b)
    assert cmp["observed"] == 5 and cmp["agree"] == 2
    assert cmp["confusion"][2][1] == 1 and cmp["confusion"][0][2] == 1
    assert cmp["occupied_iou"] == pytest.approx(1 / 3)
