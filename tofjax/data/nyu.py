"""NYUv2 as the depth-completion literature uses it (.h5 files + JSON split).

Each .h5 holds rgb (3,H,W) uint8 and depth (H,W) float metres (640x480). Protocol: resize to
half size (320x240), centre crop 304x228, and draw 500 valid depth pixels uniformly as the
sparse input, seeded per record so every run sees the same samples.
Split JSON: {"train"|"val"|"test": [{"filename": "<rel path>.h5"} or "<rel path>.h5"]}.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from tofjax.data.laser_tof import SPLIT_KEYS, check_depth

# Kinect intrinsics of NYUv2 at 640x480 (fx, fy, cx, cy).
from tofjax.errors import DataError
NYU_K = np.array([518.857901, 519.469611, 325.582449, 253.736166])
CROP_W, CROP_H = 304, 228


def load_nyu_split(path: str) -> dict:
    """{"train"|"val"|"test": [relative .h5 paths]}; unknown keys are an error."""
    try:
        with open(path) as f:
            split = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: cannot read split JSON ({type(e).__name__})") from None
    if not isinstance(split, dict):
        raise DataError(f"{path}: the split must be a JSON object with keys {list(SPLIT_KEYS)}")
    if set(split) - set(SPLIT_KEYS):
        raise DataError(f"{path}: unknown split keys {sorted(set(split) - set(SPLIT_KEYS))}; "
                        f"allowed {list(SPLIT_KEYS)}")
    out = {}
    for k, entries in split.items():
        out[k] = []
        for i, e in enumerate(entries):
            name = e.get("filename") if isinstance(e, dict) else e
            if not isinstance(name, str):
                raise DataError(f"{path}: {k}[{i}] must be a path or {{'filename': path}}")
            out[k].append(name)
    return out


def read_nyu_h5(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H,W,3) uint8, depth (H,W) float32 metres) from one .h5 file."""
    import h5py
    if not os.path.isfile(path):
        raise DataError(f"{path}: file not found")
    try:
        with h5py.File(path, "r") as f:
            rgb, depth = np.asarray(f["rgb"]), np.asarray(f["depth"])
    except KeyError as e:
        raise DataError(f"{path}: missing dataset {e}") from None
    except OSError as e:
        raise DataError(f"{path}: corrupt or unreadable HDF5 ({e})") from None
    if rgb.ndim != 3 or rgb.shape[0] != 3 or rgb.dtype != np.uint8:
        raise DataError(f"{path}: rgb must be (3,H,W) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[1:]:
        raise DataError(f"{path}: depth {depth.shape} and rgb {rgb.shape[1:]} sizes differ")
    return np.ascontiguousarray(rgb.transpose(1, 2, 0)), check_depth(depth, path)


def nyu_protocol(rgb, depth, K, num_samples: int, rng: np.random.Generator,
                 crop_hw: tuple[int, int] = (CROP_H, CROP_W)):
    """Half size, centre crop (default 304x228), num_samples uniform valid depth samples.

    `crop_hw` (224, 304) gives the model its multiple-of-16 size; the samples are drawn inside
    the final crop, so there are always num_samples of them (where the GT has that many).
    Returns rgb (h,w,3) uint8, sparse (h,w), depth (h,w) metres, K (4,) for the crop.
    """
    crop_h, crop_w = crop_hw
    h, w = depth.shape
    h2, w2 = h // 2, w // 2
    rgb = cv2.resize(rgb, (w2, h2), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth, (w2, h2), interpolation=cv2.INTER_NEAREST)
    if h2 < crop_h or w2 < crop_w:
        raise DataError(f"NYU frame {w}x{h}: too small for the {crop_w}x{crop_h} crop at half size")
    y0, x0 = (h2 - crop_h) // 2, (w2 - crop_w) // 2
    rgb, depth = rgb[y0:y0 + crop_h, x0:x0 + crop_w], depth[y0:y0 + crop_h, x0:x0 + crop_w]
    fx, fy, cx, cy = np.asarray(K, np.float64) * np.array([w2 / w, h2 / h, w2 / w, h2 / h])
    valid = np.flatnonzero(depth > 0)
    pick = rng.choice(valid, size=min(num_samples, len(valid)), replace=False)
    sparse = np.zeros(depth.size, np.float32)
    sparse[pick] = depth.ravel()[pick]
    return rgb, sparse.reshape(depth.shape), depth, np.array([fx, fy, cx - x0, cy - y0])


class NyuSource:
    """NYUv2 records for pipeline.make_dataset; load(i) -> rgb, tof (500 samples), visual None, gt, K."""

    def __init__(self, root: str, split_file: str, split: str, num_samples: int = 500, seed: int = 0,
                 crop_hw: tuple[int, int] = (CROP_H, CROP_W)):
        splits = load_nyu_split(split_file)
        if split not in splits:
            raise DataError(f"{split_file}: no split {split!r}")
        self.root, self.files, self.num_samples, self.seed = root, splits[split], num_samples, int(seed)
        self.crop_hw = tuple(int(v) for v in crop_hw)

    def __len__(self) -> int:
        return len(self.files)

    def load(self, i: int) -> dict:
        path = os.path.join(self.root, self.files[i])
        rgb, depth = read_nyu_h5(path)
        rgb, sparse, depth, K = nyu_protocol(rgb, depth, NYU_K, self.num_samples,
                                             np.random.default_rng([self.seed, i, 500]), self.crop_hw)
        return {"rgb": rgb, "tof": sparse, "visual": None, "gt": depth, "K": K}
