"""tofjax.mapping.navigate on a small copy of the distant-wall scene: a long-range sensor plans
around the wall early, a short-range one commits late (longer path, more replans)."""

import numpy as np
import pytest

from tofjax.data.synthetic import intrinsics_for_size, render_frame
from tofjax.mapping import navigate as nav
from tofjax.mapping import occupancy as occ


def test_long_range_depth_finds_the_shorter_way_around():
    scene, start, goal, cam_h, lo, hi = nav.planning_scene("wall", scale=0.3)
    spec = occ.grid_for_bounds(lo, hi, 0.1)
    K = intrinsics_for_size(16, 24)
    out = {}
    for reach in (1.0, 15.0):
        def depth_fn(pose, k, reach=reach):
            d = render_frame(scene, pose, K, 16, 24)["depth"]
            return np.where(d <= reach, d, 0.0), K
        out[reach] = nav.navigate(scene, start, goal, cam_h, depth_fn, spec, occ.MapParams(stride=1),
                                  nav.NavConfig(max_frames=80))
    near, far = out[1.0], out[15.0]
    assert near["success"] and far["success"], (near["reason"], far["reason"])
    straight = float(np.linalg.norm(goal - start))
    assert straight < far["path_length"] < near["path_length"]
    assert near["replans"] > far["replans"] >= 0
    assert np.linalg.norm(far["trace"][-1] - goal) <= 0.5
    assert len(far["trace"]) == far["frames"] + 1


def test_planning_scene_names():
    with pytest.raises(ValueError, match="unknown"):
        nav.planning_scene("maze")
    scene, start, goal, *_ = nav.planning_scene("dead_end")
    assert goal[0] - start[0] == 25 and len(scene.box_min) == 11
