"""Sequences with poses for mapping: frames of RGB + depth inputs, intrinsics and camera poses.

Two layouts:
- `tofjax make-data` (LASER-ToF layout): SEQ/color/<name>.png, SEQ/gt/, SEQ/sparse/ (ToF),
  SEQ/sparse_visual/ (ToF&Visual), SEQ/poses.txt (one camera-to-world 4x4 row-major a line,
  metres, in the order of the sorted colour frames), intrinsics.json in SEQ or its parent;
- Redwood / ICL-NUIM (`../shared/data/livingroom_seq`): rgbd.match, odometry.log (camera-to-world
  4x4 blocks), camera_primesense.json; its depth is the GT, the ToF is simulated from it
  (`tofjax.data.livingroom`: clipped at 1.5 m, edges removed, noise), ToF&Visual adds keypoints.

Every bad input is a DataError whose one-line message names the file (and frame or field).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from tofjax.errors import ConfigError
from tofjax.errors import DataError

from tofjax.data.laser_tof import read_depth_png, read_rgb
LAYOUTS = ("laser_tof", "redwood")


@dataclasses.dataclass(frozen=True)
class Sequence:
    """root: the folder; layout: one of LAYOUTS; names: (F,) frame names; poses: (F,4,4)
    camera-to-world, metres; K: (4,) fx, fy, cx, cy pixels for `size` (h, w) or for any size if
    size is None (then scaled from the frames' own size, see `intrinsics_for`)."""

    root: str
    layout: str
    names: tuple
    poses: np.ndarray
    K: np.ndarray
    size: tuple | None
    _source: object = None

    def __len__(self) -> int:
        return len(self.names)

    def intrinsics_for(self, height: int, width: int) -> np.ndarray:
        if self.size is None:
            return np.asarray(self.K, np.float64)
        kh, kw = self.size
        return np.asarray(self.K, np.float64) * np.array([width / kw, height / kh, width / kw, height / kh])

    def load(self, i: int, inputs: str) -> dict:
        """Frame i -> rgb (H,W,3) uint8, depth (H,W) float32 metres (0 = none) of the chosen input
        (tof, tof_visual or gt), K (4,), pose (4,4), path (the depth file, for messages)."""
        if inputs not in ("tof", "tof_visual", "gt"):
            raise ConfigError(f"inputs {inputs!r}: one of tof, tof_visual, gt")
        if self.layout == "redwood":
            rec = self._source.load(i)
            depth = {"tof": rec["tof"], "tof_visual": rec["visual"], "gt": rec["gt"]}[inputs]
            path = os.path.join(self.root, self._source.pairs[i][0])
            rgb = rec["rgb"]
        else:
            folder = {"tof": "sparse", "tof_visual": "sparse_visual", "gt": "gt"}[inputs]
            path = os.path.join(self.root, folder, self.names[i] + ".png")
            depth = read_depth_png(path)
            rgb = read_rgb(self._color_path(i))
            if rgb.shape[:2] != depth.shape:
                raise DataError(f"{path}: size {depth.shape[1]}x{depth.shape[0]} differs from "
                                f"{self._color_path(i)} {rgb.shape[1]}x{rgb.shape[0]}")
        h, w = depth.shape
        return {"rgb": rgb, "depth": np.asarray(depth, np.float32), "K": self.intrinsics_for(h, w),
                "pose": self.poses[i], "path": path}

    def _color_path(self, i: int) -> str:
        color = os.path.join(self.root, "color")
        for ext in (".png", ".jpg", ".jpeg"):
            p = os.path.join(color, self.names[i] + ext)
            if os.path.isfile(p):
                return p
        raise DataError(f"{color}: no colour frame {self.names[i]}")


def check_poses(poses, where: str) -> np.ndarray:
    """(F,4,4) float64 rigid camera-to-world transforms, or a DataError naming the frame."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DataError(f"{where}: poses must be 4x4 matrices, got shape {poses.shape}")
    for i, p in enumerate(poses):
        if not np.all(np.isfinite(p)):
            raise DataError(f"{where}: frame {i}: pose has NaN or inf")
        R = p[:3, :3]
        if not np.allclose(p[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) \
                or np.linalg.det(R) < 0:
            raise DataError(f"{where}: frame {i}: not a rigid camera-to-world transform (rotation and "
                            "translation, last row 0 0 0 1)")
    return poses


def _read_poses_txt(path: str, count: int) -> np.ndarray:
    try:
        rows = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot read poses ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if rows.shape[1] != 16:
        raise DataError(f"{path}: expected 16 numbers a line (a 4x4 camera-to-world pose), got {rows.shape[1]}")
    if rows.shape[0] != count:
        raise DataError(f"{path}: {rows.shape[0]} poses for {count} colour frames")
    return check_poses(rows.reshape(-1, 4, 4), path)


def open_sequence(path: str, *, tof_range: float = 1.5, seed: int = 0) -> Sequence:
    """The sequence in `path` (layout detected). tof_range: metres, the simulated ToF's clip for
    the Redwood layout (its depth is the GT)."""
    if not os.path.isdir(path):
        raise DataError(f"{path}: no such sequence folder")
    if os.path.isfile(os.path.join(path, "rgbd.match")):
        return _open_redwood(path, tof_range, seed)
    if os.path.isdir(os.path.join(path, "color")):
        return _open_laser_tof(path)
    raise DataError(f"{path}: neither a make-data sequence (color/, poses.txt) nor a Redwood one (rgbd.match)")


def _open_laser_tof(path: str) -> Sequence:
    from tofjax.data.pipeline import read_dataset_intrinsics

    color = os.path.join(path, "color")
    names = tuple(sorted(os.path.splitext(n)[0] for n in os.listdir(color)
                         if n.lower().endswith((".png", ".jpg", ".jpeg"))))
    if not names:
        raise DataError(f"{color}: no .png or .jpg frames")
    poses_path = os.path.join(path, "poses.txt")
    if not os.path.isfile(poses_path):
        raise DataError(f"{poses_path}: missing (camera poses are needed to build a map)")
    poses = _read_poses_txt(poses_path, len(names))
    for folder in (path, os.path.dirname(os.path.abspath(path))):
        found = read_dataset_intrinsics(folder)
        if found is not None:
            K, size = found
            _check_K(K, os.path.join(folder, "intrinsics.json"))
            return Sequence(path, "laser_tof", names, poses, K, size)
    raise DataError(f"{path}: no intrinsics.json in it or its parent folder")


def _open_redwood(path: str, tof_range: float, seed: int) -> Sequence:
    from tofjax.data.livingroom import LivingRoomSource, read_poses

    cam = os.path.join(path, "camera_primesense.json")
    odo = os.path.join(path, "odometry.log")
    for f in (cam, odo):
        if not os.path.isfile(f):
            raise DataError(f"{f}: missing")
    source = LivingRoomSource(path, max_range=tof_range, seed=seed, input_mode="tof_visual")
    poses = check_poses(read_poses(odo), odo)
    if len(poses) != len(source):
        raise DataError(f"{odo}: {len(poses)} poses for {len(source)} frames in rgbd.match")
    _check_K(source.K, cam)
    names = tuple(os.path.splitext(os.path.basename(d))[0] for d, _ in source.pairs)
    return Sequence(path, "redwood", names, poses, np.asarray(source.K, np.float64), None, source)


def _check_K(K, where: str) -> None:
    K = np.asarray(K, np.float64)
    if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
        raise DataError(f"{where}: intrinsics must be finite with positive focal lengths, got {K.tolist()}")


def up_axis(poses) -> tuple[int, float]:
    """(world axis 0/1/2, sign) closest to 'up' for cameras held upright: minus the mean of the
    cameras' y (image-down) axes."""
    down = np.asarray(poses, np.float64)[:, :3, 1].mean(axis=0)
    axis = int(np.argmax(np.abs(down)))
    return axis, float(-np.sign(down[axis]) or 1.0)
