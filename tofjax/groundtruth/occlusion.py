"""Remove background points seen through a sparse foreground (min filters), density and scores.

A projected point-cloud map is sparse: between the projected points of a near surface there
are empty pixels, and points of surfaces *behind* it fall into those gaps although a camera
would never see them. The paper removes them with a minimum filter (its eq. 1-2, in
../shared/reference/PAPER_TABLES.md beside the repository). Two filters are offered, chosen by name
(`OCCLUSION_FILTERS`, `apply_occlusion_filter`):

* "min" (`windowed_min_filter`): the paper's text taken literally, D_gt = MinFilter(Proj(M)),
  every returned pixel replaced by the minimum of its w x w window.
* "tolerance" (`min_filter_occlusion`): a pixel is kept unchanged or removed, never changed;
  it is removed when its window holds a clearly nearer pixel:

    (1)  d_min(p) = min { d(q) : q in W_w(p), d(q) > 0 }       (w x w window around p,
                                                              valid pixels only, p included)
    (2)  keep p  iff  d(p) - d_min(p) <= tau(d_min(p)),   tau(d) = max(tau0, alpha * d)

"tolerance" is the GT pipeline's default: it is the closer of the two to the exact depth in
every case of experiments/results/gt_filters.md ("min" moves pixels behind a foreground edge,
on slanted surfaces and under range noise towards the camera; see the README).

The tolerance grows with depth because both the sensor's range noise and the depth step
between neighbouring pixels of a slanted surface grow with depth (for a floor seen at grazing
angle, a pixel's z changes by about z^2 / (f h) per row); a fixed tolerance would eat far
floors and walls.

Choices and why (defaults; all configurable):
* window 3 (3x3): the window must be wider than the holes of a foreground surface in the
  projected map, or background points in the middle of a hole survive. Holes grow in pixels
  with the image size: for the simulated LiDAR maps 3x3 suffices at 160x120, 5x5 is needed
  at 320x240 and 7x7 at 640x480 (`pipeline.auto_window`, the GT pipeline's default). Bigger
  windows cost density twice with "tolerance": edge erosion (background pixels within w // 2
  pixels of a foreground edge go too) and slanted surfaces (the z step across the window
  grows with w). With "min" the same pixels are not removed but take the nearer depth.
* tau0 = 0.10 m: a few times the LiDAR's ~2 cm range noise plus map registration error.
* alpha = 0.10: at 160x120 (f ~ 134 px) a floor 8 m ahead seen from 1.5 m height changes z
  by ~0.3 m per row; alpha = 0.05 with a 5x5 window deleted such floors wholesale in the
  static-vs-motion study (density 0.74 -> 0.45) while removing no extra leaks. At 640x480
  the step per pixel is 4x smaller and alpha = 0.05 is enough.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from tofjax.errors import ConfigError, InputError

__all__ = ["min_filter_occlusion", "windowed_min_filter", "apply_occlusion_filter", "OCCLUSION_FILTERS",
           "check_occlusion_filter", "density", "compare_depth", "TABLE3_COLUMNS"]

# Names accepted wherever the occlusion filter is chosen (functions, GT options, CLI flags).
OCCLUSION_FILTERS = ("tolerance", "min")


def check_occlusion_filter(name, field: str = "occlusion_filter") -> str:
    """Return `name` if it is one of `OCCLUSION_FILTERS`, else a one-line ValueError naming `field`."""
    if name not in OCCLUSION_FILTERS:
        raise ConfigError(f"{field}: unknown filter {name!r}; choose from {list(OCCLUSION_FILTERS)}")
    return name


def _check_depth(depth, name: str) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2 or d.size == 0:
        raise InputError(f"{name}: expected a non-empty (H, W) depth map, got shape {d.shape}")
    return d


def _valid(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


def _check_window(window) -> int:
    if int(window) != window or window < 1 or window % 2 == 0:
        raise ConfigError(f"window: must be an odd integer >= 1, got {window}")
    return int(window)


def _window_min_of_returns(d: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """(H, W) minimum over each w x w window of the valid pixels; +inf where none is valid.

    Empty pixels must not win the minimum, so they (and the outside of the image) count as
    +inf; with 0 taken literally every pixel within w // 2 of a hole would become 0.
    """
    filled = np.where(valid, d, np.inf).astype(np.float32)
    return ndimage.minimum_filter(filled, size=window, mode="constant", cval=np.inf)


def min_filter_occlusion(
    depth,
    *,
    window: int = 3,
    tau0: float = 0.10,
    alpha: float = 0.10,
    return_removed: bool = False,
):
    """Apply eq. (1)-(2) (see the module docstring) to a projected depth map.

    Args:
      depth: (H, W) z-depth, metres, 0 = empty.
      window: odd window size w >= 1 (3 -> 3x3, 5 -> 5x5; 1 disables the filter).
      tau0: absolute tolerance, metres (>= 0).
      alpha: relative tolerance, fraction of d_min (>= 0).
      return_removed: also return the (H, W) bool mask of removed pixels.

    Returns:
      (H, W) float32 depth with occluded pixels set to 0 [, removed mask].
    """
    d = _check_depth(depth, "depth")
    window = _check_window(window)
    if not (np.isfinite(tau0) and tau0 >= 0 and np.isfinite(alpha) and alpha >= 0):
        raise ConfigError(f"tau0/alpha: must be finite and >= 0, got tau0={tau0}, alpha={alpha}")
    valid = _valid(d)
    d_min = _window_min_of_returns(d, valid, window)
    tau = np.maximum(np.float32(tau0), np.float32(alpha) * d_min)
    removed = valid & (d - d_min > tau)
    out = np.where(valid & ~removed, d, 0.0).astype(np.float32)
    return (out, removed) if return_removed else out


def windowed_min_filter(depth, *, window: int = 3, fill_empty: bool = False) -> np.ndarray:
    """The paper's eq. (1)-(2) as written: D_gt(p) = min of the projected map over the w x w
    window around p.

    Empty pixels (0 or non-finite = no return) never win the minimum (they count as +inf, and
    so does the outside of the image). By default an empty pixel also stays empty: the filter
    corrects the depth of pixels that have a return and does not invent returns where the map
    has none (sky, beyond max range, holes at a surface's border); this is what a user of a GT
    map, where 0 means "no GT here", expects. `fill_empty=True` gives the literal formula over
    the whole image, which also writes the window minimum into empty pixels next to a return;
    experiments/gt_filters.py measures that variant too.

    Args:
      depth: (H, W) z-depth, metres, 0 = empty.
      window: odd window size w >= 1 (3 -> 3x3, 5 -> 5x5; 1 returns the map unchanged).
      fill_empty: also fill empty pixels that have a return in their window.

    Returns:
      (H, W) float32 depth, metres, 0 = empty.
    """
    d = _check_depth(depth, "depth")
    window = _check_window(window)
    valid = _valid(d)
    d_min = _window_min_of_returns(d, valid, window)
    keep = np.isfinite(d_min) if fill_empty else valid
    return np.where(keep, d_min, 0.0).astype(np.float32)


def apply_occlusion_filter(depth, occlusion_filter: str = "tolerance", *, window: int = 3,
                           tau0: float = 0.10, alpha: float = 0.10) -> np.ndarray:
    """Run the occlusion filter named `occlusion_filter` (one of `OCCLUSION_FILTERS`).

    Args:
      depth: (H, W) z-depth, metres, 0 = empty.
      occlusion_filter: "tolerance" (`min_filter_occlusion`) or "min" (`windowed_min_filter`,
        the paper's plain windowed minimum; tau0 and alpha are not used).
      window: odd window size w >= 1. tau0 (metres), alpha: tolerances of "tolerance".

    Returns:
      (H, W) float32 depth, metres, 0 = empty.
    """
    if check_occlusion_filter(occlusion_filter) == "min":
        return windowed_min_filter(depth, window=window)
    return min_filter_occlusion(depth, window=window, tau0=tau0, alpha=alpha)


def density(depth, region=None) -> float:
    """Share of pixels with a valid depth (> 0, finite), in [0, 1].

    Args:
      depth: (H, W) metres.
      region: optional (H, W) bool; density is then counted over the region's pixels only
        (e.g. the pixels where the scene has a surface within range).
    """
    d = _check_depth(depth, "depth")
    valid = _valid(d)
    if region is None:
        return float(valid.mean())
    region = np.asarray(region, dtype=bool)
    if region.shape != d.shape:
        raise InputError(f"region: shape {region.shape} does not match depth {d.shape}")
    n = int(region.sum())
    return float((valid & region).sum() / n) if n else 0.0


TABLE3_COLUMNS = ("rmse", "rel", "max_depth_test", "max_depth_ref", "density_test", "density_ref")


def compare_depth(test, ref, *, max_depth: float | None = None) -> dict:
    """Score depth map `test` against `ref` on pixels valid in both (the paper's Table 3).

    Args:
      test, ref: (H, W) metres, 0 = invalid.
      max_depth: optionally ignore ref pixels beyond this range (metres).

    Returns:
      dict with rmse (m), rel (mean |test - ref| / ref), mae (m), max_depth_test,
      max_depth_ref (m, largest valid depth of each map), density_test, density_ref
      (share of all pixels) and n_common (pixels scored). rmse/rel/mae are NaN when the two
      maps share no valid pixel.
    """
    t = _check_depth(test, "test")
    r = _check_depth(ref, "ref")
    if t.shape != r.shape:
        raise InputError(f"test/ref: shapes differ, {t.shape} vs {r.shape}")
    vt, vr = _valid(t), _valid(r)
    if max_depth is not None:
        vr = vr & (r <= max_depth)
    both = vt & vr
    n = int(both.sum())
    diff = (t[both] - r[both]).astype(np.float64)
    nan = float("nan")
    return {
        "rmse": float(np.sqrt(np.mean(diff**2))) if n else nan,
        "rel": float(np.mean(np.abs(diff) / r[both])) if n else nan,
        "mae": float(np.mean(np.abs(diff))) if n else nan,
        "max_depth_test": float(t[vt].max()) if vt.any() else 0.0,
        "max_depth_ref": float(r[vr].max()) if vr.any() else 0.0,
        "density_test": float(vt.mean()),
        "density_ref": float(vr.mean()),
        "n_common": n,
    }
