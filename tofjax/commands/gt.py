"""`tofjax gt`: reconstruction-based GT PNGs (uint16 mm, LASER-ToF layout) for a pose sequence.

From a map file:
    tofjax gt --map MAP.ply|.npy --poses POSES.(npy|txt|log) --intrinsics fx,fy,cx,cy|intrinsics.json
              --height H --width W --out DIR/<sequence>
From simulated Livox-like scans of a synthetic scene:
    tofjax gt --simulate hall --seed 0 --frames 20 --height 120 --width 160 --out DIR/<sequence>

Writes <out>/gt/<name>.png (name = 6-digit frame index, or the TUM timestamp when the pose file
has them), and with --simulate also <out>/poses.txt and optionally the map (--save-map).
All frames are computed before anything is written, and each file is written atomically.
"""

from __future__ import annotations

import json
import os

import numpy as np

from tofjax.commands.common import one_line_errors, parse, require
from tofjax.errors import UsageError
from tofjax.groundtruth.io import read_map, read_poses, write_gt_sequence
from tofjax.groundtruth.occlusion import OCCLUSION_FILTERS, check_occlusion_filter
from tofjax.data.synthetic_dataset import simulated_scene_map
from tofjax.groundtruth.pipeline import GT_DEFAULTS, gt_from_map
from tofjax.groundtruth.projection import check_pose

PROG = "tofjax gt"


def _define(fv):
    from absl import flags

    d = GT_DEFAULTS
    flags.DEFINE_string("map", None, "point-cloud map, world frame, metres (.ply or .npy)", flag_values=fv)
    flags.DEFINE_string("simulate", None, "SCENE_KIND: simulate LiDAR scans on a synthetic scene", flag_values=fv)
    flags.DEFINE_string("poses", None, "camera-to-world poses (.npy (F,4,4); .txt 16/12 values a row, TUM, .log)",
                        flag_values=fv)
    flags.DEFINE_string("intrinsics", None, "fx,fy,cx,cy in pixels, or an intrinsics.json with fx, fy, cx, cy",
                        flag_values=fv)
    flags.DEFINE_integer("height", None, "image height (default: from intrinsics.json)", flag_values=fv)
    flags.DEFINE_integer("width", None, "image width (default: from intrinsics.json)", flag_values=fv)
    flags.DEFINE_string("out", None, "sequence folder; GT goes to OUT/gt/", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "--simulate: scene, trajectory and noise seed", flag_values=fv)
    flags.DEFINE_integer("frames", 10, "--simulate: number of poses", flag_values=fv)
    flags.DEFINE_float("step", 0.25, "--simulate: metres between poses", flag_values=fv)
    flags.DEFINE_float("points_per_second", d["points_per_second"], "--simulate: LiDAR points per second",
                       flag_values=fv)
    flags.DEFINE_integer("scans_per_pose", d["scans_per_pose"], "--simulate: LiDAR scans per pose", flag_values=fv)
    flags.DEFINE_float("range_noise", d["range_noise"], "--simulate: LiDAR range noise, metres", flag_values=fv)
    flags.DEFINE_string("save_map", None, "--simulate: also write the accumulated map (.ply or .npy)",
                        flag_values=fv)
    # A plain string, not an enum: a bad name gets the same one-line error as every other bad input.
    flags.DEFINE_string("occlusion_filter", d["occlusion_filter"],
                        f"{' or '.join(OCCLUSION_FILTERS)}: 'tolerance' keeps or removes each pixel "
                        "(--tau0/--alpha), 'min' is the paper's plain windowed minimum", flag_values=fv)
    flags.DEFINE_string("window", str(d["window"]),
                        "min-filter window: odd integer, or auto (3 at 160 px wide, 5 at 320, 7 at 640)",
                        flag_values=fv)
    flags.DEFINE_float("tau0", d["tau0"], "'tolerance' filter: absolute tolerance, metres", flag_values=fv)
    flags.DEFINE_float("alpha", d["alpha"], "'tolerance' filter: relative tolerance, x depth", flag_values=fv)
    flags.DEFINE_float("max_depth", d["max_depth"], "metres", flag_values=fv)


def _intrinsics(arg, height, width):
    """Parse --intrinsics; returns (K (4,), height, width)."""
    if arg is None:
        raise UsageError("--intrinsics: required with --map (fx,fy,cx,cy or intrinsics.json)")
    if arg.endswith(".json"):
        if not os.path.isfile(arg):
            raise UsageError(f"--intrinsics: {arg}: file not found")
        d = json.loads(open(arg).read())
        try:
            K = [float(d[k]) for k in ("fx", "fy", "cx", "cy")]
        except KeyError as exc:
            raise UsageError(f"--intrinsics: {arg}: missing key {exc}") from None
        height = height if height is not None else d.get("height")
        width = width if width is not None else d.get("width")
    else:
        try:
            K = [float(x) for x in arg.split(",")]
        except ValueError:
            raise UsageError(f"--intrinsics: expected fx,fy,cx,cy, got {arg!r}") from None
        if len(K) != 4:
            raise UsageError(f"--intrinsics: expected 4 values fx,fy,cx,cy, got {len(K)}")
    if height is None or width is None:
        raise UsageError("--height/--width: required (or give an intrinsics.json that has them)")
    return np.array(K), int(height), int(width)


def _run(args) -> str:
    window = args.window
    if window != "auto":
        try:
            window = int(window)
        except ValueError:
            raise UsageError(f"--window: expected an odd integer or 'auto', got {window!r}") from None
    check_occlusion_filter(args.occlusion_filter, "--occlusion-filter")
    filt = dict(occlusion_filter=args.occlusion_filter, window=window, tau0=args.tau0, alpha=args.alpha,
                max_depth=args.max_depth)
    stamps = None
    if args.map:
        if not args.poses:
            raise UsageError("--poses: required with --map")
        K, h, w = _intrinsics(args.intrinsics, args.height, args.width)
        world = read_map(args.map)
        poses, stamps = read_poses(args.poses)
        for i, pose in enumerate(poses):
            check_pose(pose, f"{args.poses}: pose {i}")
    else:
        from tofjax.data.synthetic import intrinsics_for_size

        h = args.height if args.height is not None else 120
        w = args.width if args.width is not None else 160
        if h < 1 or w < 1:
            raise UsageError(f"--height/--width: image size must be >= 1, got {h} x {w}")
        K = _intrinsics(args.intrinsics, h, w)[0] if args.intrinsics else intrinsics_for_size(h, w)
        world, poses = simulated_scene_map(args.simulate, args.frames, args.seed, step=args.step,
                                           points_per_second=args.points_per_second,
                                           scans_per_pose=args.scans_per_pose, range_noise=args.range_noise)
    gts = gt_from_map(world, poses, K, h, w, **filt)   # everything computed before writing
    write_gt_sequence(args.out, gts, stamps=stamps, poses=poses if args.simulate else None, world=world,
                      map_path=args.save_map if args.simulate else None)
    return (f"tofjax gt: wrote {len(gts)} GT frames ({h}x{w}, {args.occlusion_filter} filter, "
            f"mean density {float((gts > 0).mean()):.3f}, {len(world)} map points) to {os.path.join(args.out, 'gt')}")


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    args = parse(PROG, argv, _define, doc=__doc__)
    require(args, "out")
    if bool(args.map) == bool(args.simulate):
        raise UsageError("give exactly one of --map MAP (a point-cloud file) or --simulate SCENE_KIND")
    print(_run(args))
    return 0
