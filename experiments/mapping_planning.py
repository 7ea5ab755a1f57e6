"""The planning effect: a simulated camera robot maps as it goes (`tofjax.mapping.navigate`) with
raw ToF, model-completed and exact depth, through a dead-end corridor and past a distant wall.

    python experiments/mapping_planning.py --workdir runs/ckpt_small --out experiments/results/mapping_planning

Camera: the training size of the checkpoint (64x96 for the demo config), LASER-ToF intrinsics
scaled to it (62 x 48 degrees), 1.0 m above the floor, pitched 5 degrees down, turned toward a
point 1 m ahead on its path, 0.25 m per frame. Map: 0.1 m voxels, rays cut at 15 m, every pixel,
OctoMap's sensor model; plan: heights 0.7-1.3 m, obstacles inflated by a 0.3 m robot radius,
unknown = free, A* replanned when a cell of the remaining path becomes blocked. Raw ToF:
`tofjax.data.tof_sim.simulate_tof` (~3 m); completed: the checkpoint's prediction from RGB + that
ToF (or from ToF&Visual: `simulate_visual_points` keypoints where the ToF has none); exact: the
renderer's depth (0 beyond 40 m). Writes OUT.md (table) and OUT.png (paths).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from tofjax.data.slam_sim import combine_tof_visual, simulate_visual_points
from tofjax.data.synthetic import intrinsics_for_size, render_frame
from tofjax.data.tof_sim import simulate_tof
from tofjax.mapping import navigate as nav
from tofjax.mapping import occupancy as occ
from tofjax.mapping import views

SOURCES = ("tof", "model", "model_tv", "gt")
LABELS = {"tof": "raw ToF", "model": "completed from ToF", "model_tv": "completed from ToF&Visual",
          "gt": "exact depth"}


def model_fn(workdir: str, checkpoint: str):
    """(predict(rgb uint8 (H,W,3), tof (H,W), K (4,)) -> (H,W) metres, config, step)."""
    from tofjax.inference import predictor
    from tofjax.data.sample import assemble_sample
    from tofjax.inference import load_checkpoint

    config, model, variables, step = load_checkpoint(workdir, checkpoint)
    forward = predictor(model)

    def predict(rgb, tof, K, seed):
        s = assemble_sample(rgb, tof, np.zeros_like(tof), K, int(config.data.num_points),
                            np.random.default_rng(seed), max_depth=float(config.model.max_depth))
        return np.asarray(forward(variables, {k: v[None] for k, v in s.items()}))[0, ..., 0]

    return predict, config, step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--checkpoint", default="latest")
    p.add_argument("--out", default="experiments/results/mapping_planning")
    p.add_argument("--scenes", default=",".join(nav.PLANNING_SCENES))
    p.add_argument("--sources", default=",".join(SOURCES))
    p.add_argument("--note", default="", help="a sentence on how the checkpoint was trained, for OUT.md")
    args = p.parse_args()

    predict, config, step = model_fn(args.workdir, args.checkpoint)
    H, W = int(config.data.height), int(config.data.width)
    K = intrinsics_for_size(H, W)
    params = occ.MapParams(max_range=15.0, stride=1)
    cfg = nav.NavConfig()
    rows, runs = [], {}
    for name in args.scenes.split(","):
        scene, start, goal, cam_h, lo, hi = nav.planning_scene(name)
        spec = occ.grid_for_bounds(lo, hi, 0.1)
        for src in args.sources.split(","):
            def depth_fn(pose, k, src=src, scene=scene):
                if src == "gt":
                    return render_frame(scene, pose, K, H, W)["depth"], K
                tof = simulate_tof(scene, pose, K, H, W, seed=[k, 1])
                if src == "tof":
                    return tof, K
                frame = render_frame(scene, pose, K, H, W)
                if src == "model_tv":   # visual-SLAM points where the ToF has no return
                    tof = combine_tof_visual(tof, simulate_visual_points(frame["rgb"], frame["depth"], [k, 3]))
                return predict(frame["rgb"], tof, K, [k, 2]), K

            t0 = time.perf_counter()
            r = nav.navigate(scene, start, goal, cam_h, depth_fn, spec, params, cfg)
            r["seconds"] = time.perf_counter() - t0
            r["straight"] = float(np.linalg.norm(goal - start))
            runs[(name, src)] = (r, spec, scene, start, goal, cam_h)
            rows.append({"scene": name, "depth": src, **{k: r[k] for k in ("success", "reason", "path_length",
                                                                               "replans", "frames", "straight")}})
            print(f"{name:>9} {src:>6}: {r['reason']:>9} path {r['path_length']:6.2f} m replans {r['replans']:3d} "
                  f"frames {r['frames']:4d} ({r['seconds']:.0f} s)", flush=True)
    diag = first_frame_errors(predict, K, H, W) if any(s.startswith("model") for s in args.sources.split(",")) else []
    with open(args.out + ".json", "w") as f:
        json.dump({"workdir": os.path.abspath(args.workdir), "checkpoint_step": int(step), "rows": rows,
                   "first_frame": diag}, f, indent=1)
    write_report(args, rows, runs, step, H, W, cfg, diag)


def first_frame_errors(predict, K, H, W) -> list:
    """The completed depth of each scene's first frame (at the start, facing the goal) against the
    exact depth: RMSE, the share of pixels predicted more than 1 m short (phantom obstacles in
    front of the true surface), and the medians in the rows around the horizon."""
    from tofjax.data.synthetic import look_pose

    out = []
    for name in nav.PLANNING_SCENES:
        scene, start, goal, cam_h, _, _ = nav.planning_scene(name)
        yaw = math.atan2(goal[1] - start[1], goal[0] - start[0])
        pose = look_pose(np.array([start[0], start[1], cam_h]), yaw, math.radians(nav.NavConfig().pitch_deg))
        frame = render_frame(scene, pose, K, H, W)
        tof = simulate_tof(scene, pose, K, H, W, seed=[0, 1])
        pred, gt = predict(frame["rgb"], tof, K, [0, 2]), frame["depth"]
        ok = gt > 0
        band = np.zeros_like(ok)
        band[int(0.375 * H):int(0.625 * H)] = True
        sel = ok & band
        out.append({"scene": name, "rmse": float(np.sqrt(np.mean((pred[ok] - gt[ok]) ** 2))),
                    "short_1m": float(np.mean(pred[ok] < gt[ok] - 1.0)),
                    "horizon_exact_median": float(np.median(gt[sel])),
                    "horizon_pred_median": float(np.median(pred[sel])), "tof_pixels": int((tof > 0).sum())})
    return out


def write_report(args, rows, runs, step, H, W, cfg, diag) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = ["# The planning effect: raw ToF vs completed vs exact depth", "",
             f"`python experiments/mapping_planning.py --workdir {args.workdir} --checkpoint {args.checkpoint}` "
             f"(checkpoint step {step}). {args.note}", "",
             f"Camera {W}x{H}, 1.0 m high, pitched {-cfg.pitch_deg:g} deg down, "
             f"{cfg.step} m per frame, at most {cfg.max_frames} frames; map 0.1 m voxels, rays cut at 15 m; A* on "
             f"the plan of heights 0.7-1.3 m, obstacles inflated by {cfg.robot_radius} m, unknown = free, "
             "replanned when the remaining path is blocked. Success = within "
             f"{cfg.goal_tolerance} m of the goal without touching the true geometry.", "",
             "| scene | depth | success | end | path length (m) | straight line (m) | replans | frames |",
             "|---|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {LABELS[r['depth']]} | {'yes' if r['success'] else 'no'} | {r['reason']} | "
                     f"{r['path_length']:.2f} | {r['straight']:.1f} | {r['replans']} | {r['frames']} |")
    if diag:
        lines += ["", "The completed depth (from ToF) of the first frame, at the start facing the goal, against the "
                  "exact depth:", "",
                  "| scene | ToF pixels | RMSE (m) | pixels > 1 m short | median depth, middle quarter of rows: "
                  "exact / completed (m) |", "|---|---:|---:|---:|---:|"]
        for d in diag:
            lines.append(f"| {d['scene']} | {d['tof_pixels']} | {d['rmse']:.2f} | {100 * d['short_1m']:.0f} % | "
                         f"{d['horizon_exact_median']:.1f} / {d['horizon_pred_median']:.1f} |")
    lines += ["", "![paths](mapping_planning.png)", ""]
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines))
    scenes = sorted({k[0] for k in runs}, key=list(nav.PLANNING_SCENES).index)
    sources = [s for s in SOURCES if any(k[1] == s for k in runs)]
    fig, axes = plt.subplots(len(scenes), len(sources), figsize=(5 * len(sources), 3.6 * len(scenes)), squeeze=False)
    for i, name in enumerate(scenes):
        for j, src in enumerate(sources):
            r, spec, scene, start, goal, cam_h = runs[(name, src)]
            plan = views.band_plan(np.asarray(occ.classify(r["grid"], occ.MapParams())), spec, (2, 1.0),
                                   cam_h - cfg.band, cam_h + cfg.band)
            img = np.full(plan.shape + (3,), 0.6)
            img[plan == 1] = 1.0
            img[plan == 2] = 0.0
            ax = axes[i, j]
            lo = spec.lower
            ax.imshow(np.transpose(img, (1, 0, 2)), origin="lower",
                      extent=[lo[0], lo[0] + spec.shape[0] * spec.voxel, lo[1], lo[1] + spec.shape[1] * spec.voxel])
            for blo, bhi in zip(scene.box_min, scene.box_max):   # true walls at camera height, outlined
                if blo[2] < cam_h < bhi[2] and (bhi[0] - blo[0]) * (bhi[1] - blo[1]) < 200:
                    ax.add_patch(plt.Rectangle(blo[:2], *(bhi[:2] - blo[:2]), fill=False, ec="tab:blue", lw=0.6))
            t = r["trace"]
            ax.plot(t[:, 0], t[:, 1], "r-", lw=1.5)
            ax.plot(*start, "go")
            ax.plot(*goal, "r*", ms=10)
            ax.set_title(f"{name}, {LABELS[src]}: {r['reason']}, {r['path_length']:.1f} m, {r['replans']} replans",
                         fontsize=9)
            ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=80)
    print(f"wrote {args.out}.md and {args.out}.png")


if __name__ == "__main__":
    main()
