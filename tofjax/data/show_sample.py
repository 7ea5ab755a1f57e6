"""`tofjax show-sample DIR --index I --out X.png`: RGB | ToF-only | ToF&Visual | GT side by side.

Depth panels share one colour map (turbo, 0 m to the GT's 99th percentile) with a scale bar
in metres; sparse points are drawn slightly enlarged so they stay visible.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from tofjax.data.laser_tof import DataError, write_png
from tofjax.data.pipeline import LaserToFSource


def colorize(depth: np.ndarray, vmax: float, grow: int = 0) -> np.ndarray:
    """(H,W) metres -> (H,W,3) uint8 BGR, black where 0; grow dilates points by that many pixels."""
    d = depth
    if grow > 0:
        d = cv2.dilate(depth.astype(np.float32), np.ones((2 * grow + 1,) * 2, np.uint8))
        # dilation takes the farthest neighbour; prefer the nearest real point where one exists
        d = np.where(depth > 0, depth, d)
    img = cv2.applyColorMap((np.clip(d / vmax, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[d <= 0] = 0
    return img


def scale_bar(width: int, vmax: float) -> np.ndarray:
    """A horizontal colour bar with tick labels in metres, (40,width,3) uint8 BGR."""
    bar = np.zeros((40, width, 3), np.uint8)
    ramp = np.linspace(0, 255, width).astype(np.uint8)[None].repeat(14, 0)
    bar[4:18] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    for k in range(6):
        x = int(k / 5 * (width - 1))
        cv2.line(bar, (x, 18), (x, 22), (255, 255, 255), 1)
        label = f"{k / 5 * vmax:.1f} m"
        cv2.putText(bar, label, (min(max(x - 15, 0), width - 50), 36), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return bar


def render_sample(rec: dict) -> np.ndarray:
    """Panels of one record (rgb, tof, visual, gt) as one BGR uint8 image."""
    gt = rec["gt"]
    vmax = float(np.percentile(gt[gt > 0], 99)) if (gt > 0).any() else 1.0
    h, w = gt.shape
    grow = max(0, int(round(w / 320)))
    panels = [cv2.cvtColor(rec["rgb"], cv2.COLOR_RGB2BGR), colorize(rec["tof"], vmax, grow),
              colorize(rec["visual"], vmax, grow), colorize(gt, vmax)]
    titles = ["RGB", f"ToF ({int((rec['tof'] > 0).sum())} px)",
              f"ToF&Visual ({int((rec['visual'] > 0).sum())} px)", "GT"]
    for img, t in zip(panels, titles):
        cv2.putText(img, t, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    row = np.concatenate(panels, axis=1)
    return np.concatenate([row, scale_bar(row.shape[1], vmax)], axis=0)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="tofjax show-sample", description=__doc__.splitlines()[0])
    p.add_argument("root", help="dataset folder (LASER-ToF layout with split.json)")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--out", required=True, help="PNG to write")
    args = p.parse_args(argv)
    try:
        src = LaserToFSource(args.root, args.split, "tof_visual")
        if not 0 <= args.index < len(src):
            raise DataError(f"--index: {args.index} outside split {args.split!r} of {len(src)} records")
        write_png(args.out, render_sample(src.load(args.index)))
    except DataError as e:
        print(f"show-sample: {e}", file=sys.stderr)
        return 1
    print(f"show-sample: wrote {args.out}")
    return 0
