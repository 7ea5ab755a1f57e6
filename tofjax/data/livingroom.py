"""The ICL-NUIM living-room RGB-D sequence (Redwood layout) as a third-party test set.

Its depth is the ground truth; a short-range ToF is simulated from it by clipping the range
(1.5 m by default), removing edge pixels and adding noise; visual-SLAM points come from
keypoints on its colour images, as for the synthetic data.
"""

from __future__ import annotations

import json
import os

import numpy as np

from tofjax.errors import DataError
from tofjax.data.laser_tof import read_depth_png, read_rgb
from tofjax.data.slam_sim import SlamConfig, simulate_visual_points
from tofjax.data.tof_sim import tof_from_depth


def read_intrinsics(path: str) -> np.ndarray:
    """(4,) fx, fy, cx, cy from an Open3D camera JSON (column-major 3x3)."""
    try:
        with open(path) as f:
            m = np.asarray(json.load(f)["intrinsic_matrix"], np.float64).reshape(3, 3).T
    except (OSError, KeyError, ValueError) as e:
        raise DataError(f"{path}: cannot read intrinsics ({type(e).__name__})") from None
    return np.array([m[0, 0], m[1, 1], m[0, 2], m[1, 2]])


def read_match(path: str) -> list[tuple[str, str]]:
    """(depth, colour) relative paths per frame from an rgbd.match file."""
    pairs = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise DataError(f"{path}: line {n}: expected 'depth colour', got {line.strip()!r}")
            pairs.append((parts[0], parts[1]))
    return pairs


def read_poses(path: str) -> np.ndarray:
    """(F,4,4) camera-to-world poses from a Redwood odometry.log (header line + 4 rows each)."""
    with open(path) as f:
        rows = [line.split() for line in f if line.strip()]
    if len(rows) % 5:
        raise DataError(f"{path}: expected blocks of 5 lines (header + 4x4), got {len(rows)} lines")
    return np.array([[list(map(float, r)) for r in rows[i + 1:i + 5]] for i in range(0, len(rows), 5)])


class LivingRoomSource:
    """Frames of the sequence for pipeline.make_dataset; load(i) -> rgb, tof, visual, gt, K."""

    def __init__(self, root: str, max_range: float = 1.5, seed: int = 0, input_mode: str = "tof",
                 slam: SlamConfig = SlamConfig()):
        self.root, self.max_range, self.seed, self.input_mode, self.slam = root, max_range, int(seed), input_mode, slam
        self.pairs = read_match(os.path.join(root, "rgbd.match"))
        self.K = read_intrinsics(os.path.join(root, "camera_primesense.json"))

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, i: int) -> dict:
        dpath, cpath = (os.path.join(self.root, p) for p in self.pairs[i])
        rgb, gt = read_rgb(cpath), read_depth_png(dpath)
        if gt.shape != rgb.shape[:2]:
            raise DataError(f"{dpath}: size {gt.shape[1]}x{gt.shape[0]} differs from RGB {cpath}")
        tof = tof_from_depth(gt, [self.seed, i, 1], max_range=self.max_range)
        visual = None
        if self.input_mode == "tof_visual":
            pts = simulate_visual_points(rgb, gt, [self.seed, i, 2], self.slam)
            visual = np.where(tof > 0, tof, pts).astype(np.float32)
        return {"rgb": rgb, "tof": tof, "visual": visual, "gt": gt, "K": self.K}
