"""`tofjax make-data`: write a synthetic dataset in the LASER-ToF layout.

<out>/<seq>/{color,gt,sparse,sparse_visual}/<frame>.png (and sparse_visual_<variant>/ for each of
--slam_variants, the other SLAMs of the paper's SLAM table: tofjax.data.slam_sim.SLAM_VARIANTS), <out>/<seq>/poses.txt (camera-to-world
rows, metres), <out>/intrinsics.json and <out>/split.json (val/test sequences unseen in train).
The same arguments give byte-identical files: every random draw is seeded from
(seed, sequence, frame) and PNG/JSON/text writers are deterministic. --out must be new or empty
(--overwrite replaces an earlier make-data output), and the dataset appears there only once it
is complete, so no run mixes with another's files.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import sys
import tempfile

import cv2
import numpy as np

from tofjax.errors import UsageError
from tofjax.commands.common import one_line_errors, parse, require
from tofjax.data.laser_tof import depth_to_png16, make_split, write_json, write_png
from tofjax.data.slam_sim import SLAM_VARIANTS, SlamConfig, combine_tof_visual, simulate_visual_points
from tofjax.data.synthetic import SCENE_KINDS, camera_trajectory, intrinsics_for_size, make_scene, render_frame
from tofjax.data.tof_sim import simulate_tof

PROG = "tofjax make-data"
# What make-data (and the demo, which stamps its arguments there) writes at the top of --out:
# only a folder holding nothing else may be cleared by --overwrite.
OWN_ENTRIES = re.compile(r"^(seq\d{3}_[a-z]+|split\.json|intrinsics\.json|demo_make_data_args\.json)$")


def _define(fv):
    from absl import flags

    flags.DEFINE_string("out", None, "output folder (must be new or empty, see --overwrite)", flag_values=fv)
    flags.DEFINE_bool("overwrite", False, "replace an earlier make-data output in --out (only once the new "
                      "dataset is complete)", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "seed of every random draw", flag_values=fv)
    flags.DEFINE_integer("sequences", 4, "number of sequences", flag_values=fv)
    flags.DEFINE_integer("frames", 20, "frames per sequence", flag_values=fv)
    flags.DEFINE_integer("height", 480, "image height, pixels", flag_values=fv)
    flags.DEFINE_integer("width", 640, "image width, pixels", flag_values=fv)
    flags.DEFINE_integer("test_sequences", 1, "whole sequences held out for test (never seen in train)",
                         flag_values=fv)
    flags.DEFINE_integer("val_sequences", 1, "whole sequences held out for validation (none when "
                         "--sequences is 2)", flag_values=fv)
    flags.DEFINE_bool("balance_kinds", False, "hold out test and val sequences kind by kind, so that they "
                      "cover the scene kinds evenly (default: a seeded draw over all sequences)", flag_values=fv)
    flags.DEFINE_string("kinds", ",".join(SCENE_KINDS), "scene kinds to cycle through", flag_values=fv)
    flags.DEFINE_enum("gt_source", "render", ("render", "reconstruction"),
                      "render: exact ray-cast depth; reconstruction: simulated LiDAR map (tofjax.groundtruth)",
                      flag_values=fv)
    flags.DEFINE_enum("detector", "orb", ("orb", "fast", "gftt"), "visual-SLAM keypoints", flag_values=fv)
    flags.DEFINE_integer("max_visual_points", 400, "per 640x480 frame", flag_values=fv)
    flags.DEFINE_list("slam_variants", [], "also write the ToF&Visual maps of these simulated SLAMs "
                      f"(comma list of {', '.join(SLAM_VARIANTS)}; for the shi_tomasi / no_ba protocols)",
                      flag_values=fv)
    flags.DEFINE_float("step", 0.25, "camera travel per frame, metres", flag_values=fv)
    flags.DEFINE_bool("quiet", False, "no progress bar", flag_values=fv)


def parse_args(argv):
    """The flags of make-data (absl; hyphenated names are accepted too)."""
    return parse(PROG, argv, _define, doc=__doc__)


def sequence_name(i: int, kind: str) -> str:
    return f"seq{i:03d}_{kind}"


def write_sequence(out: str, i: int, kind: str, args, progress=None) -> None:
    """Render, simulate and write one sequence."""
    h, w = args.height, args.width
    scene = make_scene(kind, args.seed * 1000 + i)
    poses = camera_trajectory(scene, args.frames, seed=args.seed * 1000 + i, step=args.step)
    K = intrinsics_for_size(h, w)
    seq = os.path.join(out, sequence_name(i, kind))
    frames = [render_frame(scene, pose, K, h, w) for pose in poses]
    if args.gt_source == "reconstruction":
        from tofjax.groundtruth import simulated_gt   # lazily: the GT part is optional here
        gts = np.asarray(simulated_gt(scene, poses, K, h, w, args.seed * 1000 + i), np.float32)
    else:
        gts = np.stack([f["depth"] for f in frames])
    slam = SlamConfig(detector=args.detector, max_points=args.max_visual_points)
    for f, (frame, pose) in enumerate(zip(frames, poses)):
        key = [args.seed, i, f]
        tof = simulate_tof(scene, pose, K, h, w, seed=key + [1])
        visual = simulate_visual_points(frame["rgb"], frame["depth"], key + [2], slam)
        name = f"{f:06d}.png"
        write_png(os.path.join(seq, "color", name), cv2.cvtColor(frame["rgb"], cv2.COLOR_RGB2BGR))
        write_png(os.path.join(seq, "gt", name), depth_to_png16(gts[f]))
        write_png(os.path.join(seq, "sparse", name), depth_to_png16(tof))
        write_png(os.path.join(seq, "sparse_visual", name), depth_to_png16(combine_tof_visual(tof, visual)))
        for variant in args.slam_variants:
            folder, cfg = SLAM_VARIANTS[variant]
            cfg = dataclasses.replace(cfg, max_points=args.max_visual_points)
            # The same seed as the default points: no_ba perturbs the very draws the BA map has.
            other = simulate_visual_points(frame["rgb"], frame["depth"], key + [2], cfg)
            write_png(os.path.join(seq, folder, name), depth_to_png16(combine_tof_visual(tof, other)))
        if progress is not None:
            progress.update(1)
    tmp = os.path.join(seq, "poses.txt.tmp")
    np.savetxt(tmp, poses.reshape(len(poses), 16), fmt="%.9f",
               header="camera-to-world 4x4 row-major per frame, metres, OpenCV camera axes")
    os.replace(tmp, os.path.join(seq, "poses.txt"))


def check_out(out: str, overwrite: bool) -> bool:
    """Refuse a non-empty --out unless --overwrite, and refuse to clear anything make-data did not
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


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    args = parse_args(argv)
    require(args, "out")
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [k for k in kinds if k not in SCENE_KINDS]
    if bad or not kinds:
        raise UsageError(f"--kinds: unknown {bad}; choose from {list(SCENE_KINDS)}")
    unknown = [v for v in args.slam_variants if v not in SLAM_VARIANTS]
    if unknown:
        raise UsageError(f"--slam_variants: unknown {unknown[0]!r}; choose from {', '.join(SLAM_VARIANTS)}")
    if args.sequences < 1 or args.frames < 1 or args.height < 8 or args.width < 8:
        raise UsageError("need --sequences >= 1, --frames >= 1 and an image of at least 8x8")
    if args.test_sequences < 1 or args.val_sequences < 0:
        raise UsageError("need --test_sequences >= 1 and --val_sequences >= 0")
    n_test, n_val = held_out(args)
    if args.sequences > 1 and n_test + n_val >= args.sequences:
        raise UsageError(f"--test_sequences {n_test} and --val_sequences {n_val} leave no training "
                         f"sequence of --sequences {args.sequences}")
    out = os.path.abspath(args.out)
    replace = check_out(out, args.overwrite)
    # Everything is written into a hidden sibling folder and renamed into place at the end, so
    # --out never holds a half-written dataset or a mix of two runs.
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.partial-", dir=parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would otherwise become --out's mode
    try:
        split = _write_dataset(tmp, kinds, args)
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
    print(f"{PROG}: wrote {args.sequences} sequences x {args.frames} frames to {args.out} "
          f"(train {len(split['train'])}, val {len(split['val'])}, test {len(split['test'])} frames)")
    return 0


def held_out(args) -> tuple[int, int]:
    """(test, val) sequences to hold out: none of either for a single sequence, no val for two."""
    if args.sequences < 2:
        return 0, 0
    return args.test_sequences, args.val_sequences if args.sequences >= 3 else 0


def _write_dataset(out: str, kinds: list[str], args) -> dict:
    """Every sequence, split.json and intrinsics.json into `out`; returns the split."""
    from tqdm import tqdm
    bar = tqdm(total=args.sequences * args.frames, desc="make-data", unit="frame", disable=args.quiet)
    for i in range(args.sequences):
        write_sequence(out, i, kinds[i % len(kinds)], args, bar)
    bar.close()
    n_test, n_val = held_out(args)
    split = make_split(out, args.seed, val_sequences=n_val, test_sequences=n_test,
                       balance_kinds=args.balance_kinds) if n_test else \
        {"train": [], "val": [], "test": []}
    if not n_test:   # one sequence: nothing can stay unseen; use it for everything, and say so
        from tofjax.data.laser_tof import list_sequence
        split["train"] = list_sequence(out, sequence_name(0, kinds[0]))
        print(f"{PROG}: warning: one sequence only: no unseen val/test sequences", file=sys.stderr)
    write_json(os.path.join(out, "split.json"), split)
    fx, fy, cx, cy = intrinsics_for_size(args.height, args.width)
    write_json(os.path.join(out, "intrinsics.json"),
               {"height": args.height, "width": args.width, "fx": fx, "fy": fy, "cx": cx, "cy": cy})
    return split
