"""Data benchmark (not a test): synthetic frame time at 640x480 and pipeline samples/s.

    python experiments/bench_data.py [--height 480 --width 640 --frames 8 --workers 0,1,2] [--cold]
        [--data DIR] [--json out.json]

--cold reads every file from the disk, not the page cache: before each timed pass every file of
the dataset is dropped from the cache (posix_fadvise DONTNEED), as a dataset larger than the
machine's memory would be read. --workers takes a comma list (grain worker processes; 0: the
main process's reader threads only). --data reuses a dataset instead of writing one.
"""

from __future__ import annotations

import argparse
import json
import os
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


def drop_from_page_cache(root: str) -> int:
    """Ask the kernel to drop every file under root from the page cache; returns the bytes."""
    total = 0
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
                total += os.fstat(fd).st_size
            finally:
                os.close(fd)
    return total


def bench_pipeline(h: int, w: int, frames: int, workers_list, batch: int, steps: int, cold: bool,
                   data: str | None) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = data or tmp
        if data is None:
            t0 = time.perf_counter()
            make_data.main(["--out", d, "--sequences", "3", "--frames", str(frames), "--height", str(h),
                            "--width", str(w), "--quiet"])
            n = 3 * frames
            print(f"make-data: {n} frames {w}x{h} in {time.perf_counter() - t0:.1f} s "
                  f"({(time.perf_counter() - t0) / n:.2f} s/frame incl. PNG writing)")
        for workers in workers_list:
            for train in (False, True):
                ds = make_loader(d, "train", batch_size=batch, train=train, worker_count=workers,
                                 shard_index=0, shard_count=1, max_depth=40.0)
                it = iter(ds)
                next(it)   # warm-up (worker start-up)
                dropped = drop_from_page_cache(d) if cold else 0
                t0 = time.perf_counter()
                for _ in range(steps):
                    b = next(it)
                dt = time.perf_counter() - t0
                if hasattr(it, "close"):
                    it.close()
                row = {"size": f"{h}x{w}", "train": train, "workers": workers, "batch": batch, "cold": cold,
                       "samples_per_s": round(steps * batch / dt, 2), "dropped_mb": round(dropped / 1e6, 1),
                       "cores": os.cpu_count()}
                rows.append(row)
                print(f"pipeline {w}x{h} train={train} workers={workers} batch={batch} cold={cold}: "
                      f"{row['samples_per_s']:.1f} samples/s ({int(np.sum(b['point_mask']))} valid points in last batch)")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--frames", type=int, default=4, help="frames per sequence for the pipeline dataset")
    p.add_argument("--workers", default="0", help="comma list of grain worker counts")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--cold", action="store_true", help="read from disk: drop the files from the page cache first")
    p.add_argument("--data", default=None, help="an existing dataset (else one is written)")
    p.add_argument("--no_frames", action="store_true", help="skip the frame-simulation timing")
    p.add_argument("--json", default=None, help="write the pipeline rows here")
    a = p.parse_args()
    if a.cold and a.data is None and a.frames < (a.steps + 3) * a.batch:
        # (the train split is one of the 3 sequences; a file read twice would come from the cache)
        p.error(f"--cold: --frames {a.frames} < (steps + 3) x batch = {(a.steps + 3) * a.batch}: "
                "the timed pass (and the warm-up and read-ahead) would read a file twice")
    if not a.no_frames:
        bench_frames(a.height, a.width)
    rows = bench_pipeline(a.height, a.width, a.frames, [int(v) for v in a.workers.split(",")], a.batch, a.steps,
                          a.cold, a.data)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
