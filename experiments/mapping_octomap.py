"""OctoMap agreement: `tofjax map --octomap` on the living-room sequence and a synthetic sequence;
the same scans go into an `octomap.OcTree` (octomap-python) at the same resolution, range and
sensor model, and every voxel of the grid is compared with the tree's.

    python experiments/mapping_octomap.py --synthetic runs/mapping_synth/data/seq000_hall \\
        --out experiments/results/mapping_octomap.md
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile

from tofjax.commands import map as map_cmd

LIVINGROOM = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "livingroom_seq")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--livingroom", default=os.path.normpath(LIVINGROOM))
    p.add_argument("--synthetic", required=True, help="a make-data sequence folder")
    p.add_argument("--out", default="experiments/results/mapping_octomap.md")
    args = p.parse_args()
    import octomap  # noqa: F401  (fail early without the extra)

    cases = [(args.livingroom, "gt", 4), (args.livingroom, "tof", 4), (args.synthetic, "gt", 1),
             (args.synthetic, "tof", 1)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (data, depth, stride) in enumerate(cases):
            out = os.path.join(tmp, str(k))
            assert map_cmd.main(["--data", data, "--depth", depth, "--out", out, "--stride", str(stride),
                                 "--octomap", "--progress=false"]) == 0
            rows.append(json.load(open(os.path.join(out, "map.json"))))
    lines = ["# OctoMap agreement", "",
             "`python experiments/mapping_octomap.py` (`tofjax map --octomap`): the same scans (the map's "
             "strided pixels back-projected with the pose, float32) inserted into `octomap.OcTree` "
             "(octomap-python 1.10, `insertPointCloud` with `maxrange` = 15 m, hit 0.7, miss 0.4, clamp "
             "0.12 / 0.97, occupied 0.5, 0.1 m) and read back voxel by voxel inside the grid. "
             "Confusion rows: ours, columns: OctoMap's (unknown / free / occupied).", "",
             "| sequence | depth | frames x rays | voxels seen | same state | occupied IoU | free IoU | "
             "max log-odds diff | ours free, OctoMap unknown | ours unknown, OctoMap free | other |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        o, c = r["octomap"], r["octomap"]["confusion"]
        other = o["observed"] - o["agree"] - c[1][0] - c[0][1]
        h = r["grid_shape"]
        lines.append(f"| {os.path.basename(os.path.normpath(r['data']))} | {r['depth']} | {r['frames']} x stride "
                     f"{r['params']['stride']} | {o['observed']:,} | {o['agree']:,} ({100 * o['agree_fraction']:.3f} %) | "
                     f"{o['occupied_iou']:.4f} | {o['free_iou']:.4f} | {o['max_log_odds_difference']:.2g} | "
                     f"{c[1][0]} | {c[0][1]} | {other} |")
    lines += ["", "Disagreements are voxels that a ray passes within float32 rounding of a voxel edge or "
              "corner: the grid computes the 3-D DDA in float32, OctoMap in double, and where two voxels are "
              "equally valid (a tie between axes, most often for a camera centre on a voxel boundary, e.g. "
              "the living room's first pose at (2, 2, -0.3) m with an axis-aligned rotation) they may step "
              "into different ones. A voxel in both maps has the same log-odds to float32 rounding unless "
              "one map missed an update or took a hit for a pass-through (a difference of 0.41, 0.85 or 1.25).", ""]
    with open(args.out, "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
