"""Speed and memory of one occupancy-map insertion (`tofjax.mapping.occupancy`), not a test.

A 640x480 depth map rendered in a synthetic hall (exact depth, 15 m ray cut), inserted with
pixel stride 4 (and the other strides given) into a 0.1 m grid of the given extent:

    python experiments/bench_mapping.py --strides 4 8 --extent 30 30 4 --frames 10 --out experiments/results/mapping_bench.json

Reports compile time, the median time of one insertion, rays/s, ray-voxel steps/s (the DDA's
visits, free and hit), distinct voxels updated per frame and per second, and memory: the grid's
bytes and XLA's temp-buffer estimate for one insertion.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from tofjax.data.synthetic import camera_trajectory, intrinsics_for_size, make_scene, render_frame
from tofjax.mapping import occupancy as occ


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--strides", type=int, nargs="+", default=[4])
    p.add_argument("--extent", type=float, nargs=3, default=[30.0, 30.0, 4.0], help="grid size x y z, metres")
    p.add_argument("--voxel", type=float, default=0.1)
    p.add_argument("--max-range", type=float, default=15.0)
    p.add_argument("--frames", type=int, default=10, help="timed insertions (different frames)")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--out", default=None, help="JSON file for the results")
    args = p.parse_args()

    scene = make_scene("hall", 3)
    poses = camera_trajectory(scene, args.frames, seed=3, step=0.3)
    K = intrinsics_for_size(args.height, args.width)
    depths = [render_frame(scene, pose, K, args.height, args.width)["depth"] for pose in poses]
    centre = poses[:, :3, 3].mean(axis=0)
    ext = np.asarray(args.extent)
    lower = centre - ext / 2
    lower[2] = -0.5
    spec = occ.grid_for_bounds(lower, lower + ext, args.voxel)
    results = {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
               "image": f"{args.width}x{args.height}", "grid_shape": list(spec.shape), "voxel_m": args.voxel,
               "max_range_m": args.max_range, "grid_bytes": spec.size * 5, "runs": []}
    print(f"grid {spec.shape} ({spec.size / 1e6:.1f} M voxels, {spec.size * 5 / 2**20:.0f} MiB log-odds + observed), "
          f"{args.width}x{args.height} frames, max range {args.max_range} m, load {results['load_avg_1min']:.1f}")
    print(f"{'stride':>6} {'rays':>6} {'compile s':>9} {'ms/frame':>9} {'Mrays/s':>8} {'M steps/s':>9} "
          f"{'voxels/frame':>12} {'M voxels/s':>10} {'temp MiB':>8}")
    for stride in args.strides:
        params = occ.MapParams(max_range=args.max_range, stride=stride)
        fn = jax.jit(lambda g, d, k, t: occ.insert_depth(g, d, k, t, spec, params), donate_argnums=0)
        grid = occ.empty_grid(spec)
        t0 = time.perf_counter()
        compiled = fn.lower(grid, depths[0], K, poses[0]).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", float("nan")) if mem is not None else float("nan")
        codes_fn = jax.jit(lambda d, k, t: occ.scan_codes(*occ.depth_rays(d, k, t, stride), spec, params))
        steps_fn = jax.jit(lambda d, k, t: _steps(d, k, t, spec, params))
        grid = jax.block_until_ready(compiled(grid, depths[0], K, poses[0]))   # warm
        times, updated, steps, rays = [], [], [], []
        for depth, pose in zip(depths, poses):
            t0 = time.perf_counter()
            grid = jax.block_until_ready(compiled(grid, depth, K, pose))
            times.append(time.perf_counter() - t0)
            updated.append(int((np.asarray(codes_fn(depth, K, pose)) > 0).sum()))
            s, r = steps_fn(depth, K, pose)
            steps.append(int(s))
            rays.append(int(r))
        ms = float(np.median(times)) * 1e3
        row = {"stride": stride, "rays_per_frame": float(np.mean(rays)), "compile_s": compile_s, "ms_per_frame": ms,
               "ms_per_frame_min": float(np.min(times)) * 1e3,
               "ray_voxel_steps_per_frame": float(np.mean(steps)), "voxels_updated_per_frame": float(np.mean(updated)),
               "rays_per_s": float(np.mean(rays)) / (ms / 1e3), "steps_per_s": float(np.mean(steps)) / (ms / 1e3),
               "voxels_updated_per_s": float(np.mean(updated)) / (ms / 1e3), "temp_bytes": temp}
        results["runs"].append(row)
        print(f"{stride:>6} {row['rays_per_frame']:>6.0f} {compile_s:>9.2f} {ms:>9.1f} {row['rays_per_s'] / 1e6:>8.2f} "
              f"{row['steps_per_s'] / 1e6:>9.1f} {row['voxels_updated_per_frame']:>12.0f} "
              f"{row['voxels_updated_per_s'] / 1e6:>10.2f} {temp / 2**20:>8.0f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
            f.write("\n")


def _steps(depth, K, pose, spec, params):
    """(ray-voxel visits in the grid incl. hits, rays cast) of one frame."""
    import jax.numpy as jnp

    origin, points, valid = occ.depth_rays(depth, K, pose, params.stride)
    dist = jnp.linalg.norm(points - origin, axis=-1)
    ends = jnp.where((dist <= params.max_range)[:, None], points,
                     origin + (points - origin) * (params.max_range / jnp.maximum(dist, 1e-30))[:, None])
    idx = occ.ray_voxels(origin, ends, spec, occ.max_ray_steps(spec, params))
    free = jnp.sum((idx < spec.size) & valid[None])
    hits = jnp.sum(valid & (dist <= params.max_range) & (occ.point_voxels(points, spec) < spec.size))
    return free + hits, jnp.sum(valid)


if __name__ == "__main__":
    main()
