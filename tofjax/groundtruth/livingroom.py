"""Reconstruction GT on third-party data: the ICL-NUIM living-room sample in ../shared/data.

Frames 0-3 (uint16 mm depth + camera-to-world odometry) are back-projected and fused into a
world-frame map, which is projected into frame 4's pose, min-filtered ("tolerance" or the
paper's plain "min") and scored against frame 4's own depth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tofjax.errors import DataError

from .io import read_depth_png, read_poses
from .occlusion import apply_occlusion_filter, check_occlusion_filter, compare_depth
from .pipeline import GT_DEFAULTS
from .projection import backproject_depth, project_points

__all__ = ["DEFAULT_ROOT", "load_sequence", "fuse_and_score"]

DEFAULT_ROOT = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "livingroom_seq"


def load_sequence(root=DEFAULT_ROOT):
    """Read the Redwood-format sample.

    Returns (depths (F, H, W) float32 metres, poses (F, 4, 4) camera-to-world, K (4,)).
    """
    root = Path(root)
    if not (root / "odometry.log").is_file():
        raise DataError(f"{root}: not a Redwood sequence folder (no odometry.log)")
    cam = json.loads((root / "camera_primesense.json").read_text())
    m = np.asarray(cam["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
    K = np.array([m[0, 0], m[1, 1], m[0, 2], m[1, 2]])
    poses, _ = read_poses(root / "odometry.log")
    files = sorted((root / "depth").glob("*.png"))
    if len(files) != len(poses):
        raise DataError(f"{root}: {len(files)} depth frames but {len(poses)} poses")
    depths = np.stack([read_depth_png(f) for f in files])
    return depths, poses, K


def fuse_and_score(root=DEFAULT_ROOT, *, map_frames=(0, 1, 2, 3), target: int = 4,
                   occlusion_filter: str = GT_DEFAULTS["occlusion_filter"], windows=(1, 3, 5),
                   tau0: float = 0.05, alpha: float = 0.02, stride: int = 1) -> dict:
    """Fuse `map_frames` into a map, project into `target`, score against its depth.

    Args:
      root: sequence folder. map_frames: frames fused into the map. target: frame scored.
      occlusion_filter: "tolerance" or "min" (`occlusion.apply_occlusion_filter`).
      windows: min-filter windows to try (1 = no filter). tau0, alpha: "tolerance" filter
        tolerances; smaller than the LiDAR defaults because this depth is dense and near (1-3 m).
      stride: back-project every stride-th pixel of the map frames.

    Returns:
      dict: n_map_points, occlusion_filter, scores {window: compare_depth dict (test =
      projected map, ref = target depth)}, and the maps `gt` {window: (H, W)} and
      `target_depth` (H, W) metres.
    """
    check_occlusion_filter(occlusion_filter)
    depths, poses, K = load_sequence(root)
    h, w = depths.shape[1:]
    world = np.concatenate([backproject_depth(depths[i], K, poses[i], stride=stride) for i in map_frames])
    raw = project_points(world, poses[target], K, h, w)
    gts = {win: apply_occlusion_filter(raw, occlusion_filter, window=win, tau0=tau0, alpha=alpha)
           for win in windows}
    scores = {win: compare_depth(g, depths[target]) for win, g in gts.items()}
    return dict(n_map_points=len(world), occlusion_filter=occlusion_filter, scores=scores, gt=gts,
                target_depth=depths[target])
