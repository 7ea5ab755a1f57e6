"""Data benchmark (not a test): synthetic frame time at 640x480 and pipeline samples/s.

    python experiments/bench_data.py [--height 480 --width 640 --frames 8 --workers 0]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from tofjax.commands import make_data
from tofjax.data.pipeline import make_loader
from tofjax.data.slam_sim import simulate_visual_points
from tofjax.data.synthetic import SCENE_KINDS, camera_trajectory, intrinsics_for_size, make_scene, render_frame
from tofjax.data.tof_sim import simulate_tof


def bench_frames(h: int, w: int, repeats: int = 2) -> None:
    K = intrinsics_for_size(h, w)
    for kind in SCENE_KINDS:
        scene = make_scene(kind, 0)
        pose = camera_trajectory(scene, 4, 0)[2]
        t = {"render": [], "tof": [], "slam": []}
        for _ in range(repeats):
            t0 = time.perf_counter()
            fr = render_frame(scene, pose, K, h, w)
            t1 = time.perf_counter()
            simulate_tof(scene, pose, K, h, w, seed=0)
            t2 = time.perf_counter()
            simulate_visual_points(fr["rgb"], fr["depth"], seed=0)
            t3 = time.perf_counter()
            t["render"].append(t1 - t0), t["tof"].append(t2 - t1), t["slam"].append(t3 - t2)
        best = {k: min(v) for k, v in t.items()}
        print(f"frame {w}x{h} {kind:<10} ({len(scene.box_min)} boxes): render {best['render'] * 1e3:6.0f} ms  "
              f"tof {best['tof'] * 1e3:5.0f} ms  slam {best['slam'] * 1e3:5.0f} ms  "
              f"total {sum(best.values()) * 1e3:6.0f} ms")


def bench_pipeline(h: int, w: int, frames: int, workers: int, batch: int, steps: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        make_data.main(["--out", d, "--sequences", "3", "--frames", str(frames), "--height", str(h),
                        "--width", str(w), "--quiet"])
        n = 3 * frames
        print(f"make-data: {n} frames {w}x{h} in {time.perf_counter() - t0:.1f} s "
              f"({(time.perf_counter() - t0) / n:.2f} s/frame incl. PNG writing)")
        for train in (False, True):
            ds = make_loader(d, "train", batch_size=batch, train=train, worker_count=workers,
                             shard_index=0, shard_count=1, max_depth=40.0)
            it = iter(ds)
            next(it)   # warm-up (worker start-up)
            t0 = time.perf_counter()
            for _ in range(steps):
                b = next(it)
            dt = time.perf_counter() - t0
            if hasattr(it, "close"):
                it.close()
            print(f"pipeline {w}x{h} train={train} workers={workers} batch={batch}: "
                  f"{steps * batch / dt:.1f} samples/s ({int(np.sum(b['point_mask']))} valid points in last batch)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--frames", type=int, default=4, help="frames per sequence for the pipeline dataset")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=8)
    a = p.parse_args()
    bench_frames(a.height, a.width)
    bench_pipeline(a.height, a.width, a.frames, a.workers, a.batch, a.steps)


if __name__ == "__main__":
    main()
