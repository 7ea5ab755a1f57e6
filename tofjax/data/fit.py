"""Bring a frame of any size to the model's multiple of 16: centre-crop or zero-pad.

The model takes any H x W divisible by 16 (the encoder halves the size four times). Real
cameras often give other sizes (e.g. 640x480 is fine, 1280x720 is not): `crop` keeps the
largest centred multiple of 16 (cx, cy shift with the crop), `pad` adds zeros at the bottom and
right (K unchanged; zero depth = missing, so padded GT never counts in the metrics).
"""

from __future__ import annotations

import numpy as np

from tofjax.errors import ConfigError, InputError

FIT_MODES = ("none", "crop", "pad")
MULTIPLE = 16


def fit_window(height: int, width: int, mode: str, multiple: int = MULTIPLE) -> tuple[int, int, int, int]:
    """(top, left, out_height, out_width) of the fitted frame in input pixel coordinates.

    crop: a window inside the image; pad: top = left = 0 and an output larger than the input.
    """
    if mode == "crop":
        h, w = height // multiple * multiple, width // multiple * multiple
        if h == 0 or w == 0:
            raise InputError(f"{width}x{height}: smaller than {multiple} pixels, nothing to crop to")
        return (height - h) // 2, (width - w) // 2, h, w
    if mode == "pad":
        return 0, 0, -(-height // multiple) * multiple, -(-width // multiple) * multiple
    if mode == "none":
        return 0, 0, height, width
    raise ConfigError(f"fit: unknown mode {mode!r}; use one of {', '.join(FIT_MODES)}")


def fit_maps(maps: dict, K, mode: str, multiple: int = MULTIPLE) -> tuple[dict, np.ndarray]:
    """Crop or pad every (H,W[,C]) array in `maps` alike (None entries pass); K (4,) follows.

    Returns (maps, K) with H and W multiples of `multiple`.
    """
    first = next(v for v in maps.values() if v is not None)
    height, width = first.shape[:2]
    top, left, h, w = fit_window(height, width, mode, multiple)
    K = np.asarray(K, np.float64).copy()
    out = {}
    for key, arr in maps.items():
        if arr is None:
            out[key] = None
        elif mode == "pad":
            pad = [(0, h - height), (0, w - width)] + [(0, 0)] * (arr.ndim - 2)
            out[key] = np.pad(arr, pad)
        else:
            out[key] = arr[top:top + h, left:left + w]
    if mode == "crop":
        K[2] -= left
        K[3] -= top
    return out, K


def size_error(width: int, height: int) -> str | None:
    """None if the model takes this size, else the reason (for one-line errors)."""
    if height % MULTIPLE or width % MULTIPLE:
        return (f"{width}x{height} is not a multiple of {MULTIPLE} (the model's requirement); "
                "pass --fit crop (centre crop) or --fit pad (zero padding)")
    return None
