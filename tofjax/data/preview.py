"""A dataset record as one picture: RGB | ToF-only | ToF&Visual | GT side by side (what
`tofjax show-sample` writes).

Depth panels share one colour map (turbo, 0 m to the GT's 99th percentile) with a scale bar
in metres; sparse points are drawn slightly enlarged so they stay visible. Titles sit in a strip
above the panels, wrapped and shrunk to fit narrow images. A ToF-only folder (no sparse_visual/)
shows an empty ToF&Visual panel.
"""

from __future__ import annotations

import os
from typing import Callable

import cv2
import numpy as np

from tofjax.data.laser_tof import visual_name
from tofjax.data.pipeline import LaserToFSource
from tofjax.errors import DataError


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


def title_lines(text: str, width: int) -> tuple[list[str], float]:
    """Fit a panel title into `width` pixels: one line at the normal size if it fits, else split
    before "(" onto two lines and shrink until each line fits. Returns (lines, font scale)."""
    def fits(lines, scale):
        return all(cv2.getTextSize(ln, FONT, scale, 1)[0][0] <= width - 2 * MARGIN for ln in lines)

    lines = [text]
    if not fits(lines, TITLE_SCALE) and " (" in text:
        head, tail = text.split(" (", 1)
        lines = [head, "(" + tail]
    scale = TITLE_SCALE
    while scale > MIN_SCALE and not fits(lines, scale):
        scale = round(scale - 0.05, 2)
    return lines, scale


FONT, TITLE_SCALE, MIN_SCALE, MARGIN, LINE_H = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 0.25, 3, 14


def title_strip(titles: list[str], width: int) -> np.ndarray:
    """Black strip with each title above its panel (panels `width` wide), never overlapping."""
    fitted = [title_lines(t, width) for t in titles]
    rows = max(len(lines) for lines, _ in fitted)
    strips = []
    for lines, scale in fitted:
        panel = np.zeros((rows * LINE_H + 4, width, 3), np.uint8)  # one per panel: text is clipped to it
        for j, line in enumerate(lines):
            cv2.putText(panel, line, (MARGIN, (j + 1) * LINE_H - 2), FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
        strips.append(panel)
    return np.concatenate(strips, axis=1)


def render_sample(rec: dict) -> np.ndarray:
    """Panels of one record (rgb, tof, visual or None, gt) as one BGR uint8 image: a title strip,
    the panels, a scale bar."""
    gt = rec["gt"]
    vmax = float(np.percentile(gt[gt > 0], 99)) if (gt > 0).any() else 1.0
    h, w = gt.shape
    grow = max(0, int(round(w / 320)))
    visual = rec.get("visual")
    panels = [cv2.cvtColor(rec["rgb"], cv2.COLOR_RGB2BGR), colorize(rec["tof"], vmax, grow),
              colorize(visual, vmax, grow) if visual is not None else np.zeros((h, w, 3), np.uint8),
              colorize(gt, vmax)]
    titles = ["RGB", f"ToF ({int((rec['tof'] > 0).sum())} px)",
              f"ToF&Visual ({int((visual > 0).sum())} px)" if visual is not None else "ToF&Visual (none)",
              "GT"]
    row = np.concatenate(panels, axis=1)
    return np.concatenate([title_strip(titles, w), row, scale_bar(row.shape[1], vmax)], axis=0)


def load_record(root: str, split: str, index: int, warn: Callable[[str], None] | None = None) -> dict:
    """Record `index` of a split with its ToF&Visual map when the folder has one (else warn and
    leave that panel empty)."""
    src = LaserToFSource(root, split, "tof")
    if not 0 <= index < len(src):
        raise DataError(f"--index: {index} outside split {split!r} of {len(src)} records")
    visual_path = os.path.join(root, visual_name(src.entries[index]["guide_name"]))
    if os.path.exists(visual_path):  # a ToF-only folder has no sparse_visual/: show the rest
        return LaserToFSource(root, split, "tof_visual").load(index)
    if warn is not None:
        warn(f"no ToF&Visual map {visual_path}; that panel stays empty")
    return src.load(index)
