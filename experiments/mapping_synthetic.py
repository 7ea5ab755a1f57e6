"""Scored maps of a large synthetic scene: raw ToF, ToF&Visual, model-completed and exact depth,
each mapped with `tofjax map` and scored against the scene's true occupancy (`tofjax.mapping.score`).

    python experiments/mapping_synthetic.py --workdir runs/ckpt_small --work runs/mapping_synth \\
        --out experiments/results/mapping_synthetic

The sequence is `tofjax make-data --kinds hall --sequences 1 --seed S` (the scene is
make_scene("hall", 1000 * S), 38.9 m x 25.3 m for S = 0), rendered at the checkpoint's training
size. Every map uses the same grid (the scene's extent within max_range + 1 m of the camera path,
heights -0.3 .. 3.0 m) and the same settings (0.1 m voxels, rays cut at 15 m, stride 1).
Writes OUT.md (table, settings, checkpoint) and OUT.png (recall by distance, top-down maps).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from tofjax.commands import map as map_cmd
from tofjax.commands import make_data
from tofjax.data.synthetic import make_scene
from tofjax.mapping import build, score, views

DEPTHS = ("tof", "tof_visual", "model", "model_tv", "gt")
LABELS = {"tof": "raw ToF", "tof_visual": "ToF&Visual", "model": "completed from ToF",
          "model_tv": "completed from ToF&Visual", "gt": "exact depth"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="trained run for --depth model")
    p.add_argument("--checkpoint", default="latest")
    p.add_argument("--work", default="runs/mapping_synth", help="scratch folder (data, maps)")
    p.add_argument("--out", default="experiments/results/mapping_synthetic", help="OUT.md and OUT.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--step", type=float, default=0.3)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--max-range", type=float, default=15.0)
    p.add_argument("--note", default="", help="a sentence on how the checkpoint was trained, for OUT.md")
    args = p.parse_args()

    data = os.path.join(args.work, "data")
    if not os.path.isdir(data):
        assert make_data.main(["--out", data, "--seed", str(args.seed), "--sequences", "1", "--kinds", "hall",
                               "--frames", str(args.frames), "--height", str(args.height), "--width",
                               str(args.width), "--step", str(args.step), "--quiet"]) == 0
    seq = os.path.join(data, "seq000_hall")
    scene = make_scene("hall", args.seed * 1000)
    poses = np.loadtxt(os.path.join(seq, "poses.txt")).reshape(-1, 4, 4)
    cams = poses[:, :3, 3]
    lo = np.maximum(scene.box_min.min(axis=0), cams.min(axis=0) - args.max_range - 1)
    hi = np.minimum(scene.box_max.max(axis=0), cams.max(axis=0) + args.max_range + 1)
    lo[2], hi[2] = -0.3, 3.0
    bounds = ",".join(f"{v:.2f}" for v in [*lo, *hi])

    results, plans = {}, {}
    bins = np.array([0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 20], np.float64)
    for depth in DEPTHS:
        out = os.path.join(args.work, "maps", depth)
        argv = ["--data", seq, "--depth", "model" if depth.startswith("model") else depth, "--out", out, "--bounds", bounds, "--stride", str(args.stride),
                "--max_range", str(args.max_range), "--progress=false"]
        if depth.startswith("model"):
            argv += ["--workdir", args.workdir, "--checkpoint", args.checkpoint,
                     "--model_input", "tof_visual" if depth == "model_tv" else "tof"]
        assert map_cmd.main(argv) == 0, depth
        grid, spec, params, rest = build.load_grid(os.path.join(out, "grid.npz"))
        if depth == DEPTHS[0]:
            solid = score.solid_voxels(scene, spec)
            surface = score.surface_voxels(solid)
            dist = score.distance_to_path(spec, surface, cams)
        s = score.score_map(rest["states"], solid, surface, dist, args.max_range, bins)
        s["map"] = json.load(open(os.path.join(out, "map.json")))
        results[depth] = s
        plans[depth] = (views.band_plan(rest["states"], spec, (2, 1.0), 0.3, 2.3), spec)
        print(f"{depth:>10}: precision {s['precision']:.3f} recall {s['recall']:.3f} IoU {s['iou']:.3f} "
              f"({s['occupied']} occupied voxels)")
    truth = np.where(score.surface_voxels(solid), 2, 0).astype(np.uint8)
    plans["truth"] = (views.band_plan(truth, spec, (2, 1.0), 0.3, 2.3), spec)
    with open(os.path.join(args.work, "scores.json"), "w") as f:
        json.dump({k: {kk: vv for kk, vv in v.items() if kk != "map"} for k, v in results.items()}, f, indent=1)
    write_report(args, results, plans, bins, spec, cams, scene, bounds)


def write_report(args, results, plans, bins, spec, cams, scene, bounds) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model_map = results["model"]["map"]
    ext = scene.box_max.max(axis=0) - scene.box_min.min(axis=0)
    lines = [
        "# Scored maps of a large synthetic scene",
        "",
        f"`python experiments/mapping_synthetic.py --workdir {args.workdir} --checkpoint {args.checkpoint}` "
        f"(seed {args.seed}). Scene: `make_scene(\"hall\", {args.seed * 1000})`, {ext[0]:.1f} m x {ext[1]:.1f} m "
        f"x {ext[2]:.1f} m (pillars, clutter, windows), not one of the training scenes; {len(cams)} frames at "
        f"{args.width}x{args.height}, {args.step} m apart, "
        f"{np.linalg.norm(np.diff(cams, axis=0), axis=1).sum():.1f} m of camera path.",
        "",
        f"Maps: `tofjax map`, 0.1 m voxels, rays cut at {args.max_range:g} m, stride {args.stride}, OctoMap's "
        f"hit 0.7 / miss 0.4 / clamp 0.12-0.97 / occupied 0.5, one grid for all (bounds {bounds} m, "
        f"{np.prod(spec.shape) / 1e6:.1f} M voxels). Completed depth: checkpoint "
        f"`{model_map['workdir']}` step {model_map['checkpoint_step']}, from the raw ToF or from ToF&Visual. {args.note}",
        "",
        "Truth: a voxel is solid if its interior overlaps a box; surface = solid with a non-solid face "
        "neighbour. Precision: mapped-occupied voxels within one voxel (26-neighbourhood) of a solid one; "
        f"recall: surface voxels within {args.max_range:g} m of the camera path with a mapped-occupied voxel "
        "within one voxel; IoU = PR / (P + R - PR).",
        "",
        "Exact depth's recall is the upper bound: the rest of the surface within 15 m was never in view "
        "(behind the camera, outside its 62 x 48 degree field of view, occluded, or too sparsely sampled at "
        f"{args.width}x{args.height}); the last column is the recall relative to it.",
        "",
        "| depth | occupied voxels | precision | recall (surface <= 15 m) | IoU | recall / exact depth's |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for d in DEPTHS:
        r = results[d]
        lines.append(f"| {LABELS[d]} | {r['occupied']:,} | {r['precision']:.3f} | {r['recall']:.3f} | {r['iou']:.3f} | "
                     f"{r['recall'] / results['gt']['recall']:.3f} |")
    lines += ["", "Fraction of the true surface mapped, by distance from the camera path:", "",
              "| distance (m) | surface voxels | " + " | ".join(LABELS[d] for d in DEPTHS) + " |",
              "|---|---:|" + "---:|" * len(DEPTHS)]
    for i in range(len(bins) - 1):
        row = results["gt"]["by_distance"][i]
        vals = " | ".join(f"{results[d]['by_distance'][i]['mapped_fraction']:.3f}" for d in DEPTHS)
        lines.append(f"| {bins[i]:g}-{bins[i + 1]:g} | {row['surface']:,} | {vals} |")
    lines += ["", "![maps](mapping_synthetic.png)", ""]
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines))

    fig = plt.figure(figsize=(15, 8.5))
    ax = fig.add_subplot(2, 3, 1)
    names = ["truth"] + [d for d in DEPTHS if d != "model_tv"]
    mids = (bins[:-1] + bins[1:]) / 2
    for d in DEPTHS:
        ax.plot(mids, [r["mapped_fraction"] for r in results[d]["by_distance"]], "o-", label=LABELS[d])
    ax.axvline(args.max_range, color="grey", ls=":", lw=1)
    ax.set_xlabel("distance from the camera path (m)")
    ax.set_ylabel("fraction of true surface mapped")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    for k, name in enumerate(names):
        plan, sp = plans[name]
        ax = fig.add_subplot(2, 3, k + 2)
        img = np.full(plan.shape + (3,), 0.6)
        img[plan == 1] = 1.0
        img[plan == 2] = 0.0
        lo = sp.lower
        ax.imshow(np.transpose(img, (1, 0, 2)), origin="lower",
                  extent=[lo[0], lo[0] + sp.shape[0] * sp.voxel, lo[1], lo[1] + sp.shape[1] * sp.voxel])
        ax.plot(cams[:, 0], cams[:, 1], "r-", lw=1.5)
        title = "true surface" if name == "truth" else \
            f"{LABELS[name]}: P {results[name]['precision']:.2f} R {results[name]['recall']:.2f}"
        ax.set_title(title + " (0.3-2.3 m)", fontsize=9)
        ax.set_xlabel("x (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=80)
    print(f"wrote {args.out}.md and {args.out}.png")


if __name__ == "__main__":
    main()
