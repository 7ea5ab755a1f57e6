"""Parameters and GFLOPs of every ablation row at 640x480 against the paper's table, as markdown.

    PYTHONPATH=. python3 experiments/ablation_cost.py [--height 480 --width 640 --points 2000]

Counted by tracing only (`jax.eval_shape`): nothing is compiled or run, so this takes seconds on
a CPU. GFLOPs in the paper's convention (`tofjax.models.flops.paper_convention_counts`) and, beside
them, the part of it from convolutions and linear layers alone.
"""

from __future__ import annotations

import argparse


def row_costs(height: int, width: int, points: int) -> list[dict]:
    from tofjax.models.flops import model_cost
    from tofjax.models.toformer import ABLATION_ROWS, PAPER_GFLOPS_480x640, model_config

    out = []
    for row, switches in ABLATION_ROWS.items():
        cfg = model_config()
        cfg.update(switches)
        paper = PAPER_GFLOPS_480x640.get(row) if (height, width) == (480, 640) else None
        out.append({"row": row, "switches": switches, **model_cost(cfg, height, width, points),
                    "paper_gflops": paper})
    return out


def markdown(rows: list[dict]) -> str:
    yes = lambda flag: "yes" if flag else "-"  # noqa: E731
    lines = ["| row | SPN | MXCA | 3D | parameters | GFLOPs (paper convention) | paper | "
             "difference | conv + linear only |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        sw = r["switches"]
        three_d = yes(sw["use_branch3d"])
        if sw["use_branch3d"] and sw["branch3d_interaction"] != "jpp":
            three_d = sw["branch3d_interaction"].replace("_", "-")
        paper, ours = r["paper_gflops"], r["gflops_paper_convention"]
        diff = f"{ours - paper:+.2f} ({100 * (ours / paper - 1):+.2f} %)" if paper else "-"
        lines.append(f"| {r['row']} | {yes(sw['use_dyspn'])} | {yes(sw['use_stage0_lgfi'])} | "
                     f"{three_d} | {r['parameters']:,} | {ours:.2f} | {paper if paper else '-'} | "
                     f"{diff} | {r['gflops_conv_linear']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--points", type=int, default=2000)
    args = parser.parse_args()
    print(markdown(row_costs(args.height, args.width, args.points)))


if __name__ == "__main__":
    main()
