"""LASER-ToF dataset layout: readers, split JSON and a sequence-level split generator.

Layout: <root>/<sequence>/color/<ts>.png (8-bit RGB), gt/<ts>.png, sparse/<ts>.png and
optionally sparse_visual/<ts>.png (uint16 millimetres, 0 = missing). A split JSON maps
"train" / "val" / "test" to lists of {"rgb_name", "gt_name", "guide_name"} paths relative to
the root; guide_name is the ToF-only map, its sparse_visual twin the ToF&Visual map.

Every failure is a DataError whose one-line message starts with the offending file.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from tofjax.errors import DataError

SPLIT_KEYS = ("train", "val", "test")
ENTRY_KEYS = ("rgb_name", "gt_name", "guide_name")



def _read(path: str, flags: int) -> np.ndarray:
    if not os.path.isfile(path):
        raise DataError(f"{path}: file not found")
    img = cv2.imread(path, flags)
    if img is None:
        raise DataError(f"{path}: corrupt or unreadable image")
    return img


def read_rgb(path: str) -> np.ndarray:
    """(H,W,3) uint8 RGB."""
    img = _read(path, cv2.IMREAD_COLOR)
    if img.dtype != np.uint8:
        raise DataError(f"{path}: colour image must be 8-bit, got {img.dtype}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # (a strided copy of img[..., ::-1] is 3x slower at 640x480)


def check_depth(depth: np.ndarray, name: str) -> np.ndarray:
    """Reject NaN, inf and negative depth; returns float32 metres."""
    depth = np.asarray(depth, np.float32)
    if not np.all(np.isfinite(depth)):
        raise DataError(f"{name}: depth has NaN or inf values")
    if (depth < 0).any():
        raise DataError(f"{name}: depth has negative values")
    return depth


def read_depth_png(path: str) -> np.ndarray:
    """(H,W) float32 metres from a uint16 millimetre PNG (0 = missing)."""
    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16:
        raise DataError(f"{path}: depth PNG must be 16-bit millimetres, got {img.dtype} "
                        f"({8 * img.dtype.itemsize}-bit)")
    if img.ndim != 2:
        raise DataError(f"{path}: depth PNG must have one channel, got shape {img.shape}")
    return img.astype(np.float32) / 1000.0


def write_png(path: str, img: np.ndarray) -> None:
    """Write a PNG atomically (temp file then rename), so no half-written file is left."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise DataError(f"{path}: PNG encoding failed")
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(buf.tobytes())
    os.replace(tmp, path)


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres (rounded; beyond 65.535 m clipped)."""
    return np.clip(np.round(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def load_split(path: str) -> dict:
    """{"train"|"val"|"test": [entry dicts]} from a split JSON, validated."""
    try:
        with open(path) as f:
            split = json.load(f)
    except FileNotFoundError:
        raise DataError(f"{path}: split file not found") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(split, dict):
        raise DataError(f"{path}: split must be a JSON object with keys {SPLIT_KEYS}")
    unknown = sorted(set(split) - set(SPLIT_KEYS))
    if unknown:
        raise DataError(f"{path}: unknown split keys {unknown}; allowed {list(SPLIT_KEYS)}")
    for key, entries in split.items():
        if not isinstance(entries, list):
            raise DataError(f"{path}: split {key!r} must be a list")
        for i, e in enumerate(entries):
            if not isinstance(e, dict) or set(e) - set(ENTRY_KEYS) or any(k not in e for k in ENTRY_KEYS):
                raise DataError(f"{path}: {key}[{i}] must have exactly the keys {list(ENTRY_KEYS)}")
    return split


VISUAL_FOLDER = "sparse_visual"  # the ToF&Visual maps of the default SLAM (ORB-SLAM3-like points)


def visual_name(guide_name: str, folder: str = VISUAL_FOLDER) -> str:
    """The ToF&Visual twin of a ToF-only path: <seq>/sparse/<ts>.png -> <seq>/<folder>/<ts>.png.

    folder: sparse_visual (default), or the folder of another simulated SLAM
    (tofjax.data.slam_sim.SLAM_VARIANTS, e.g. sparse_visual_shi_tomasi).
    """
    head, fname = os.path.split(guide_name)
    seq, leaf = os.path.split(head)
    if leaf != "sparse":
        raise DataError(f"{guide_name}: guide_name must lie in a 'sparse' folder")
    return os.path.join(seq, folder, fname)


def list_sequence(root: str, sequence: str) -> list[dict]:
    """Split entries for every colour frame of one sequence, sorted by timestamp name."""
    names = sorted(n for n in os.listdir(os.path.join(root, sequence, "color")) if n.endswith(".png"))
    return [{"rgb_name": f"{sequence}/color/{n}", "gt_name": f"{sequence}/gt/{n}",
             "guide_name": f"{sequence}/sparse/{n}"} for n in names]


def make_split(root: str, seed: int, val_sequences: int = 1, test_sequences: int = 1,
               balance_kinds: bool = False) -> dict:
    """Split whole sequences: val and test sequences are never seen in train (seeded shuffle).

    balance_kinds: sequences named `<id>_<kind>` (make-data's) are dealt kind by kind, so that
    the held-out sequences cover the scene kinds evenly instead of by chance.
    """
    seqs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d, "color")))
    if len(seqs) < val_sequences + test_sequences + 1:
        raise DataError(f"{root}: {len(seqs)} sequences, need at least "
                        f"{val_sequences + test_sequences + 1} for train/val/test")
    rng = np.random.default_rng([int(seed), 5])
    if balance_kinds:
        by_kind: dict[str, list[str]] = {}
        for name in seqs:
            by_kind.setdefault(name.split("_", 1)[-1], []).append(name)
        piles = [[group[i] for i in rng.permutation(len(group))] for _, group in sorted(by_kind.items())]
        piles = [piles[i] for i in rng.permutation(len(piles))]
        order = [pile[j] for j in range(max(map(len, piles))) for pile in piles if j < len(pile)]
    else:
        order = [seqs[i] for i in rng.permutation(len(seqs))]
    parts = {"test": order[:test_sequences], "val": order[test_sequences:test_sequences + val_sequences],
             "train": sorted(order[test_sequences + val_sequences:])}
    return {k: [e for s in sorted(v) for e in list_sequence(root, s)] for k, v in parts.items()}


def read_entry(root: str, entry: dict, input_mode: str = "tof", visual_folder: str = VISUAL_FOLDER) -> dict:
    """Read one frame: rgb (H,W,3) uint8, tof (H,W), visual (H,W) or None, gt (H,W) metres.

    visual is the ToF&Visual map (input_mode "tof_visual") read from `visual_folder`, None for
    "tof". All maps must share the RGB size.
    """
    rgb_path = os.path.join(root, entry["rgb_name"])
    rgb = read_rgb(rgb_path)
    out = {"rgb": rgb, "tof": read_depth_png(os.path.join(root, entry["guide_name"])),
           "gt": read_depth_png(os.path.join(root, entry["gt_name"])), "visual": None}
    paths = {"tof": entry["guide_name"], "gt": entry["gt_name"]}
    if input_mode == "tof_visual":
        paths["visual"] = visual_name(entry["guide_name"], visual_folder)
        out["visual"] = read_depth_png(os.path.join(root, paths["visual"]))
    elif input_mode != "tof":
        raise DataError(f"input_mode: unknown {input_mode!r}; use 'tof' or 'tof_visual'")
    for k, rel in paths.items():
        if out[k].shape != rgb.shape[:2]:
            raise DataError(f"{os.path.join(root, rel)}: size {out[k].shape[1]}x{out[k].shape[0]} "
                            f"differs from RGB {rgb_path} {rgb.shape[1]}x{rgb.shape[0]}")
    return out
