"""A simulated camera robot that maps as it goes and replans on the map's plan at camera height.

Each frame: take a depth map at the current pose (any `depth_fn`: exact render, simulated ToF,
a network's completion), insert it into the occupancy grid, collapse the heights within
`band` of the camera to a plan, inflate its occupied cells by the robot's radius, and check the
remaining path; if a cell of it is now blocked, replan with A* (unknown = free). The robot's own footprint
(robot_radius around it) counts as free. Then move `step` metres along the path, the camera turned toward a point `lookahead` metres ahead on it.
Stops at the goal (success), on a collision with the true geometry, when no path is left, or
after max_frames.

Scenes for it (`planning_scene`): "dead_end", a corridor that opens toward the start and is
closed 14 m in, with the goal behind its end wall; "wall", a single 14 m wall across the way,
14 m ahead of the start. World frame: z up, metres.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tofjax.errors import ConfigError
from tofjax.data.scenes import MAT, Scene
from tofjax.mapping import occupancy as occ
from tofjax.mapping import planning, views

PLANNING_SCENES = ("dead_end", "wall")


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """step, lookahead, robot_radius, goal_tolerance, band: metres; pitch_deg: camera pitch
    (negative = down); max_frames: frame budget."""

    step: float = 0.25
    lookahead: float = 1.0
    robot_radius: float = 0.3
    goal_tolerance: float = 0.5
    band: float = 0.3
    pitch_deg: float = -5.0
    max_frames: int = 300


def _box_scene(name, boxes, path):
    lo = np.array([b[0] for b in boxes], np.float64)
    hi = np.array([b[1] for b in boxes], np.float64)
    mat = np.array([MAT[b[2]] for b in boxes], np.int32)
    rng = np.random.default_rng(len(boxes))
    tint = (1.0 + rng.uniform(-0.1, 0.1, (len(boxes), 3))).astype(np.float32)
    return Scene(name, 0, lo, hi, mat, tint, np.asarray(path, np.float64), False, False)


def _room(x0, y0, x1, y1, h, t=0.3):
    return [((x0 - t, y0 - t, -t), (x1 + t, y1 + t, 0.0), "concrete"),
            ((x0 - t, y0 - t, h), (x1 + t, y1 + t, h + t), "ceiling_tile"),
            ((x0 - t, y0 - t, 0.0), (x1 + t, y0, h), "white_paint"),
            ((x0 - t, y1, 0.0), (x1 + t, y1 + t, h), "white_paint"),
            ((x0 - t, y0, 0.0), (x0, y1, h), "brick"),
            ((x1, y0, 0.0), (x1 + t, y1, h), "brick")]


def planning_scene(name: str, scale: float = 1.0):
    """(scene, start (2,), goal (2,), camera height, lower (3,), upper (3,) of the map volume).

    scale shrinks every length (tests use small copies)."""
    s, h = float(scale), 3.0
    if name == "dead_end":
        boxes = _room(0, -10 * s, 36 * s, 10 * s, h)
        boxes += [((6 * s, -1.55 * s, 0), (20 * s, -1.25 * s, h), "white_paint"),    # the corridor's sides
                  ((6 * s, 1.25 * s, 0), (20 * s, 1.55 * s, h), "white_paint"),
                  ((20 * s, -1.55 * s, 0), (20.3 * s, 1.55 * s, h), "dark_wood"),    # its closed end
                  ((9 * s, -1.25 * s, 1.1), (9.6 * s, -1.23 * s, 1.9), "poster"),
                  ((14 * s, 1.23 * s, 1.1), (14.6 * s, 1.25 * s, 1.9), "poster")]
        start, goal = (2 * s, 0.0), (27 * s, 0.0)
        lower, upper = (-0.4, -10.4 * s, -0.2), (36.4 * s, 10.4 * s, h + 0.2)
    elif name == "wall":
        boxes = _room(0, -12 * s, 40 * s, 12 * s, h)
        boxes += [((16 * s, -7 * s, 0), (16.3 * s, 7 * s, h), "white_paint"),
                  ((16 * s - 0.02, -2 * s, 1.0), (16 * s, -1.2 * s, 2.0), "poster")]
        start, goal = (2 * s, 0.0), (32 * s, 0.0)
        lower, upper = (-0.4, -12.4 * s, -0.2), (40.4 * s, 12.4 * s, h + 0.2)
    else:
        raise ConfigError(f"planning_scene: unknown {name!r}; one of {PLANNING_SCENES}")
    scene = _box_scene(name, boxes, [(*start, 1.0), (*goal, 1.0)])
    return scene, np.array(start), np.array(goal), 1.0, np.array(lower), np.array(upper)


def _cell(spec: occ.GridSpec, xy) -> tuple[int, int]:
    rc = np.floor((np.asarray(xy, np.float64) - spec.lower[:2]) / spec.voxel).astype(int)
    return int(np.clip(rc[0], 0, spec.shape[0] - 1)), int(np.clip(rc[1], 0, spec.shape[1] - 1))


def _centre(spec: occ.GridSpec, cell) -> np.ndarray:
    return spec.lower[:2] + (np.asarray(cell, np.float64) + 0.5) * spec.voxel


def _advance(points, dist):
    """Walk `dist` metres along the polyline points (P,2) from points[0]: (new position, the rest
    of the polyline from there)."""
    pos = points[0]
    for i in range(1, len(points)):
        seg = np.linalg.norm(points[i] - pos)
        if seg >= dist:
            new = pos + (points[i] - pos) * (dist / max(seg, 1e-12))
            return new, np.concatenate([new[None], points[i:]])
        dist -= seg
        pos = points[i]
    return pos, pos[None]


def navigate(scene: Scene, start, goal, cam_height: float, depth_fn, spec: occ.GridSpec,
             params: occ.MapParams, cfg: NavConfig = NavConfig(), solid=None) -> dict:
    """Drive from start (2,) to goal (2,) metres, mapping with depth_fn(pose (4,4), frame index)
    -> (depth (H,W) metres, K (4,)). solid: (nx,ny,nz) bool true geometry for the collision check
    (default: `score.solid_voxels(scene, spec)`).

    Returns success, reason (goal / collision / no_path / frames), path_length (metres driven),
    replans (plans after the first), frames, trace (F+1,2) positions, grid (the final map).
    """
    from tofjax.data.synthetic import look_pose
    from tofjax.mapping import score

    if solid is None:
        solid = score.solid_voxels(scene, spec)
    up = (2, 1.0)
    lo_h, hi_h = cam_height - cfg.band, cam_height + cfg.band
    truth = views.band_plan(np.where(solid, occ.OCCUPIED, occ.UNSEEN), spec, up, lo_h, hi_h)
    r_cells = int(math.ceil(cfg.robot_radius / spec.voxel))
    too_close = planning.inflate(truth, max(int(round(0.5 * cfg.robot_radius / spec.voxel)), 0))
    insert = occ.make_inserter(spec, params)
    grid = occ.empty_grid(spec)
    pos, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    yaw = math.atan2(goal[1] - pos[1], goal[0] - pos[0])
    route, replans, length, trace, reason = None, 0, 0.0, [pos.copy()], "frames"
    frames = 0
    for k in range(cfg.max_frames):
        pose = look_pose(np.array([pos[0], pos[1], cam_height]), yaw, math.radians(cfg.pitch_deg))
        depth, K = depth_fn(pose, k)
        grid = insert(grid, np.asarray(depth, np.float32), np.asarray(K, np.float32), pose.astype(np.float32),
                      origin_key=occ.origin_voxel_key(pose, spec.voxel))
        frames = k + 1
        blocked = planning.inflate(views.band_plan(np.asarray(occ.classify(grid, params)), spec, up, lo_h, hi_h),
                                   r_cells)
        # The robot stands there: its own footprint is free, whatever the map says (noisy depth
        # puts hits at the camera; without this the robot is walled in by its own sensor).
        rc = _cell(spec, pos)
        rr, cc = np.ogrid[:blocked.shape[0], :blocked.shape[1]]
        blocked &= (rr - rc[0]) ** 2 + (cc - rc[1]) ** 2 > r_cells ** 2
        cells = None if route is None else [_cell(spec, p) for p in route]
        if route is None or planning.path_blocked(cells, blocked) or blocked[_cell(spec, goal)]:
            found = planning.astar(blocked, _cell(spec, pos), _cell(spec, goal))
            if route is not None:
                replans += 1
            if found is None:
                reason = "no_path"
                break
            route = np.concatenate([pos[None], [_centre(spec, c) for c in found[1:]], goal[None]])
        new, route = _advance(route, cfg.step)
        length += float(np.linalg.norm(new - pos))
        pos = new
        trace.append(pos.copy())
        if too_close[_cell(spec, pos)]:
            reason = "collision"
            break
        if np.linalg.norm(pos - goal) <= cfg.goal_tolerance:
            reason = "goal"
            break
        ahead, _ = _advance(route, cfg.lookahead)
        if np.linalg.norm(ahead - pos) > 1e-6:
            yaw = math.atan2(ahead[1] - pos[1], ahead[0] - pos[0])
    return {"success": reason == "goal", "reason": reason, "path_length": length, "replans": replans,
            "frames": frames, "trace": np.array(trace), "grid": grid}
