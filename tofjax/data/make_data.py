"""`tofjax make-data`: write a synthetic dataset in the LASER-ToF layout.

<out>/<seq>/{color,gt,sparse,sparse_visual}/<frame>.png, <out>/<seq>/poses.txt (camera-to-world
rows, metres), <out>/intrinsics.json and <out>/split.json (val/test sequences unseen in train).
The same arguments give byte-identical files: every random draw is seeded from
(seed, sequence, frame) and PNG/JSON/text writers are deterministic.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

from tofjax.data.laser_tof import depth_to_png16, make_split, write_json, write_png
from tofjax.data.slam_sim import SlamConfig, combine_tof_visual, simulate_visual_points
from tofjax.data.synthetic import SCENE_KINDS, camera_trajectory, intrinsics_for_size, make_scene, render_frame
from tofjax.data.tof_sim import simulate_tof


def parse_args(argv):
    p = argparse.ArgumentParser(prog="tofjax make-data", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=20, help="frames per sequence")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--kinds", default=",".join(SCENE_KINDS), help="scene kinds to cycle through")
    p.add_argument("--gt-source", choices=("render", "reconstruction"), default="render",
                   help="render: exact ray-cast depth; reconstruction: simulated LiDAR map (tofjax.groundtruth)")
    p.add_argument("--detector", choices=("orb", "fast", "gftt"), default="orb", help="visual-SLAM keypoints")
    p.add_argument("--max-visual-points", type=int, default=400, help="per 640x480 frame")
    p.add_argument("--step", type=float, default=0.25, help="camera travel per frame, metres")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p.parse_args(argv)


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
        if progress is not None:
            progress.update(1)
    tmp = os.path.join(seq, "poses.txt.tmp")
    np.savetxt(tmp, poses.reshape(len(poses), 16), fmt="%.9f",
               header="camera-to-world 4x4 row-major per frame, metres, OpenCV camera axes")
    os.replace(tmp, os.path.join(seq, "poses.txt"))


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [k for k in kinds if k not in SCENE_KINDS]
    if bad or not kinds:
        print(f"make-data: --kinds: unknown {bad}; choose from {list(SCENE_KINDS)}", file=sys.stderr)
        return 2
    if args.sequences < 1 or args.frames < 1 or args.height < 8 or args.width < 8:
        print("make-data: need --sequences >= 1, --frames >= 1 and an image of at least 8x8", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    from tqdm import tqdm
    bar = tqdm(total=args.sequences * args.frames, desc="make-data", unit="frame", disable=args.quiet)
    for i in range(args.sequences):
        write_sequence(args.out, i, kinds[i % len(kinds)], args, bar)
    bar.close()
    n_test = 1 if args.sequences >= 2 else 0
    n_val = 1 if args.sequences >= 3 else 0
    split = make_split(args.out, args.seed, val_sequences=n_val, test_sequences=n_test) if n_test else \
        {"train": [], "val": [], "test": []}
    if not n_test:   # one sequence: nothing can stay unseen; use it for everything, and say so
        from tofjax.data.laser_tof import list_sequence
        split["train"] = list_sequence(args.out, sequence_name(0, kinds[0]))
        print("make-data: one sequence only: no unseen val/test sequences", file=sys.stderr)
    write_json(os.path.join(args.out, "split.json"), split)
    fx, fy, cx, cy = intrinsics_for_size(args.height, args.width)
    write_json(os.path.join(args.out, "intrinsics.json"),
               {"height": args.height, "width": args.width, "fx": fx, "fy": fy, "cx": cx, "cy": cy})
    print(f"make-data: wrote {args.sequences} sequences x {args.frames} frames to {args.out} "
          f"(train {len(split['train'])}, val {len(split['val'])}, test {len(split['test'])} frames)")
    return 0
