"""Writing a synthetic dataset in the LASER-ToF layout: the function behind `tofjax make-data`,
the demo and the sweep.

<out>/<seq>/{color,gt,sparse,sparse_visual}/<frame>.png (and sparse_visual_<variant>/ for each
of `slam_variants`, the other SLAMs of the paper's SLAM table: tofjax.data.slam_sim.SLAM_VARIANTS),
<out>/<seq>/poses.txt (camera-to-world rows, metres), <out>/intrinsics.json and
<out>/split.json (val/test sequences unseen in train). The same spec gives byte-identical files:
every random draw is seeded from (seed, sequence, frame) and the PNG/JSON/text writers are
deterministic. `out` must be new or empty (overwrite=True replaces an earlier output of this
function), and the dataset appears there only once it is complete, so no run mixes with
another's files.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import sys
import tempfile
from typing import Callable

import cv2
import numpy as np

from tofjax.data.laser_tof import depth_to_png16, list_sequence, make_split, write_json, write_png
from tofjax.data.slam_sim import SLAM_VARIANTS, SlamConfig, combine_tof_visual, simulate_visual_points
from tofjax.data.synthetic import SCENE_KINDS, camera_trajectory, intrinsics_for_size, make_scene, render_frame
from tofjax.data.tof_sim import simulate_tof
from tofjax import groundtruth
from tofjax.errors import ConfigError, InputError, UsageError

# What this writes at the top of `out` (and the demo's stamp of its arguments): only a folder
# holding nothing else may be cleared by overwrite=True.
OWN_ENTRIES = re.compile(r"^(seq\d{3}_[a-z]+|split\.json|intrinsics\.json|demo_make_data_args\.json)$")
GT_SOURCES = ("render", "reconstruction")
DETECTORS = ("orb", "fast", "gftt")


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """What to write (the flags of `tofjax make-data`, the sweep config's `make_data`)."""

    sequences: int = 4
    frames: int = 20  # per sequence
    height: int = 480  # pixels
    width: int = 640
    seed: int = 0  # of every random draw
    test_sequences: int = 1  # whole sequences held out for test (never seen in train)
    val_sequences: int = 1  # held out for validation (none when there are only 2 sequences)
    balance_kinds: bool = False  # hold out test and val kind by kind (default: a seeded draw)
    kinds: tuple[str, ...] = SCENE_KINDS  # scene kinds to cycle through
    gt_source: str = "render"  # exact ray-cast depth, or "reconstruction" (simulated LiDAR map)
    detector: str = "orb"  # visual-SLAM keypoints
    max_visual_points: int = 400  # per 640x480 frame
    slam_variants: tuple[str, ...] = ()  # also the ToF&Visual maps of these simulated SLAMs
    step: float = 0.25  # camera travel per frame, metres

    def __post_init__(self):
        for name in ("kinds", "slam_variants"):  # a comma list from a flag or a config is welcome
            value = getattr(self, name)
            if isinstance(value, str):
                object.__setattr__(self, name, tuple(v for v in value.split(",") if v))
            else:
                object.__setattr__(self, name, tuple(value))

    def check(self) -> None:
        """One-line ConfigError naming the field for anything that cannot be written."""
        bad = [k for k in self.kinds if k not in SCENE_KINDS]
        if bad or not self.kinds:
            raise ConfigError(f"kinds: unknown {bad}; choose from {list(SCENE_KINDS)}")
        unknown = [v for v in self.slam_variants if v not in SLAM_VARIANTS]
        if unknown:
            raise ConfigError(f"slam_variants: unknown {unknown[0]!r}; choose from {', '.join(SLAM_VARIANTS)}")
        if self.gt_source not in GT_SOURCES or self.detector not in DETECTORS:
            raise ConfigError(f"gt_source {self.gt_source!r} / detector {self.detector!r}: use one of "
                              f"{GT_SOURCES} / {DETECTORS}")
        if self.sequences < 1 or self.frames < 1 or self.height < 8 or self.width < 8:
            raise ConfigError("need sequences >= 1, frames >= 1 and an image of at least 8x8")
        if self.test_sequences < 1 or self.val_sequences < 0:
            raise ConfigError("need test_sequences >= 1 and val_sequences >= 0")
        n_test, n_val = self.held_out()
        if self.sequences > 1 and n_test + n_val >= self.sequences:
            raise ConfigError(f"test_sequences {n_test} and val_sequences {n_val} leave no training "
                              f"sequence of sequences {self.sequences}")

    def held_out(self) -> tuple[int, int]:
        """(test, val) sequences to hold out: none of either for a single sequence, no val for two."""
        if self.sequences < 2:
            return 0, 0
        return self.test_sequences, self.val_sequences if self.sequences >= 3 else 0


def sequence_name(i: int, kind: str) -> str:
    return f"seq{i:03d}_{kind}"


def write_dataset(out: str, spec: DatasetSpec, *, overwrite: bool = False, progress: bool = True,
                  warn: Callable[[str], None] | None = None) -> dict:
    """Write `spec`'s dataset to `out` (atomically); returns the split {"train", "val", "test"}."""
    spec.check()
    out = os.path.abspath(out)
    replace = check_out(out, overwrite)
    # Everything is written into a hidden sibling folder and renamed into place at the end, so
    # `out` never holds a half-written dataset or a mix of two runs.
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.partial-", dir=parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would otherwise become out's mode
    try:
        split = _write_all(tmp, spec, progress, warn or _print_warning)
        if replace:
            old = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.old-", dir=parent)
            os.rename(out, os.path.join(old, "data"))
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            if os.path.isdir(out):
                os.rmdir(out)  # empty, checked above
            os.rename(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return split


def _print_warning(message: str) -> None:
    print(f"tofjax make-data: warning: {message}", file=sys.stderr)


def check_out(out: str, overwrite: bool) -> bool:
    """Refuse a non-empty `out` unless overwrite, and refuse to clear anything this did not
    write. Returns True if an earlier output is to be replaced."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out}: is a file")
    entries = sorted(os.listdir(out)) if os.path.isdir(out) else []
    if not entries:
        return False
    if not overwrite:
        raise UsageError(f"--out {out}: not empty ({len(entries)} entries, e.g. {entries[0]!r}); choose a new "
                         "folder, or pass --overwrite to replace an earlier make-data output")
    foreign = [e for e in entries if not OWN_ENTRIES.match(e)]
    if foreign:
        raise UsageError(f"--out {out}: holds {foreign[0]!r}, which make-data does not write; "
                         "--overwrite only replaces a folder of make-data's own files")
    return True


def write_sequence(out: str, i: int, kind: str, spec: DatasetSpec, progress=None) -> None:
    """Render, simulate and write one sequence."""
    h, w = spec.height, spec.width
    scene = make_scene(kind, spec.seed * 1000 + i)
    poses = camera_trajectory(scene, spec.frames, seed=spec.seed * 1000 + i, step=spec.step)
    K = intrinsics_for_size(h, w)
    seq = os.path.join(out, sequence_name(i, kind))
    frames = [render_frame(scene, pose, K, h, w) for pose in poses]
    if spec.gt_source == "reconstruction":
        gts = np.asarray(groundtruth.simulated_gt(scene, poses, K, h, w, spec.seed * 1000 + i), np.float32)
    else:
        gts = np.stack([f["depth"] for f in frames])
    slam = SlamConfig(detector=spec.detector, max_points=spec.max_visual_points)
    for f, (frame, pose) in enumerate(zip(frames, poses)):
        key = [spec.seed, i, f]
        tof = simulate_tof(scene, pose, K, h, w, seed=key + [1])
        visual = simulate_visual_points(frame["rgb"], frame["depth"], key + [2], slam)
        name = f"{f:06d}.png"
        write_png(os.path.join(seq, "color", name), cv2.cvtColor(frame["rgb"], cv2.COLOR_RGB2BGR))
        write_png(os.path.join(seq, "gt", name), depth_to_png16(gts[f]))
        write_png(os.path.join(seq, "sparse", name), depth_to_png16(tof))
        write_png(os.path.join(seq, "sparse_visual", name), depth_to_png16(combine_tof_visual(tof, visual)))
        for variant in spec.slam_variants:
            folder, cfg = SLAM_VARIANTS[variant]
            cfg = dataclasses.replace(cfg, max_points=spec.max_visual_points)
            # The same seed as the default points: no_ba perturbs the very draws the BA map has.
            other = simulate_visual_points(frame["rgb"], frame["depth"], key + [2], cfg)
            write_png(os.path.join(seq, folder, name), depth_to_png16(combine_tof_visual(tof, other)))
        if progress is not None:
            progress.update(1)
    tmp = os.path.join(seq, "poses.txt.tmp")
    np.savetxt(tmp, poses.reshape(len(poses), 16), fmt="%.9f",
               header="camera-to-world 4x4 row-major per frame, metres, OpenCV camera axes")
    os.replace(tmp, os.path.join(seq, "poses.txt"))


def _write_all(out: str, spec: DatasetSpec, progress: bool, warn: Callable[[str], None]) -> dict:
    """Every sequence, split.json and intrinsics.json into `out`; returns the split."""
    from tqdm import tqdm

    bar = tqdm(total=spec.sequences * spec.frames, desc="make-data", unit="frame", disable=not progress)
    for i in range(spec.sequences):
        write_sequence(out, i, spec.kinds[i % len(spec.kinds)], spec, bar)
    bar.close()
    n_test, n_val = spec.held_out()
    split = make_split(out, spec.seed, val_sequences=n_val, test_sequences=n_test,
                       balance_kinds=spec.balance_kinds) if n_test else {"train": [], "val": [], "test": []}
    if not n_test:   # one sequence: nothing can stay unseen; use it for everything, and say so
        split["train"] = list_sequence(out, sequence_name(0, spec.kinds[0]))
        warn("one sequence only: no unseen val/test sequences")
    write_json(os.path.join(out, "split.json"), split)
    fx, fy, cx, cy = intrinsics_for_size(spec.height, spec.width)
    write_json(os.path.join(out, "intrinsics.json"),
               {"height": spec.height, "width": spec.width, "fx": fx, "fy": fy, "cx": cx, "cy": cy})
    return split


def simulated_scene_map(kind: str, frames: int, seed: int, *, step: float = 0.25, **options):
    """A synthetic scene of `kind`, a camera path of `frames` poses `step` metres apart and the
    LiDAR map scanned along it -> (world points (P,3) metres, poses (F,4,4) camera-to-world).
    options: simulate_map's (points_per_second, scans_per_pose, range_noise)."""
    if kind not in SCENE_KINDS:
        raise ConfigError(f"--simulate: unknown scene kind {kind!r}; choose from {list(SCENE_KINDS)}")
    if frames < 1:
        raise ConfigError(f"--frames: must be >= 1, got {frames}")
    scene = make_scene(kind, seed)
    poses = camera_trajectory(scene, frames, seed, step=step)
    world = groundtruth.simulate_map(scene, poses, seed, **options)
    if len(world) == 0:
        raise InputError(f"--simulate: no LiDAR returns in scene {kind!r}")
    return world, poses
