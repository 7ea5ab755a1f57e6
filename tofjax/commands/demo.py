"""`tofjax demo --workdir W`: the whole experiment loop in minutes on a CPU.

1. writes a small synthetic LASER-ToF-layout dataset (W/data, `tofjax make-data`),
2. trains tofjax/configs/synthetic_demo.py on it (W/run: checkpoints, logs, TensorBoard),
3. evaluates the test split under the tof and tof_visual protocols against the nearest-fill and
   inverse-distance baselines,
4. writes W/report/README.md with the tables, the training curve, REL-by-range plots and panels.
"""

from __future__ import annotations

import json
import os

from tofjax.errors import UsageError
from tofjax.commands.common import one_line_errors, parse, require
from tofjax.configs import CONFIG_DIR

DEMO_CONFIG = os.path.join(CONFIG_DIR, "synthetic_demo.py")  # shipped with the package


def _define(fv):
    from absl import flags

    flags.DEFINE_string("workdir", None, "demo folder (data, run, report)", flag_values=fv)
    flags.DEFINE_integer("sequences", 4, "synthetic sequences (1 val + 1 test, the rest train)", flag_values=fv)
    flags.DEFINE_integer("frames", 16, "frames per sequence", flag_values=fv)
    flags.DEFINE_integer("steps", -1, "training steps (-1: the config's epochs)", flag_values=fv)
    flags.DEFINE_string("protocols", "tof,tof_visual", "evaluation protocols", flag_values=fv)
    flags.DEFINE_integer("num_panels", 3, "panel PNGs per protocol", flag_values=fv)
    flags.DEFINE_bool("progress", True, "progress bars", flag_values=fv)


def _plot_training(workdir: str, path: str) -> bool:
    from tofjax.logging_utils import read_jsonl
    from tofjax.evaluation.report import plt

    rows = read_jsonl(os.path.join(workdir, "train.jsonl"))
    val = read_jsonl(os.path.join(workdir, "val.jsonl")) if os.path.exists(os.path.join(workdir, "val.jsonl")) else []
    if not rows:
        return False
    fig, ax = plt.subplots(figsize=(6, 3), dpi=120)
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="train loss (L1+L2, multi-scale)")
    if val:
        ax.plot([r["step"] for r in val], [r["rmse"] for r in val], "o-", label="val RMSE [m]")
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


@one_line_errors("tofjax demo")
def main(argv: list[str]) -> int:
    if not any(a == "--config" or a.startswith("--config=") for a in argv):
        argv = ["--config", DEMO_CONFIG] + list(argv)
    fv = parse("tofjax demo", argv, _define, with_config=True, doc=__doc__)
    require(fv, "workdir")
    if fv.sequences < 3:
        raise UsageError("--sequences must be at least 3 (train, val and test sequences)")
    import logging

    from tofjax.evaluation import evaluate, report
    from tofjax.training import train
    from tofjax.commands import make_data

    logging.basicConfig(level=logging.WARNING)
    config = fv.config
    data_root = os.path.join(fv.workdir, "data")
    run_dir = os.path.join(fv.workdir, "run")
    report_dir = os.path.join(fv.workdir, "report")
    args = ["--out", data_root, "--sequences", str(fv.sequences), "--frames", str(fv.frames),
            "--height", str(config.data.height), "--width", str(config.data.width), "--seed", str(config.seed)]
    stamp = os.path.join(data_root, "demo_make_data_args.json")
    if os.path.exists(os.path.join(data_root, "split.json")):
        # Re-running a demo reuses its data, but never data made with other arguments.
        made_with = json.load(open(stamp, encoding="utf-8")) if os.path.exists(stamp) else None
        if made_with != args:
            raise UsageError(f"{data_root} holds a dataset made with other arguments; "
                             "use a new --workdir or delete that folder")
        print(f"[1/4] synthetic data: reusing {data_root}")
    else:
        print(f"[1/4] synthetic data -> {data_root}")
        # --overwrite: a folder with nothing but make-data's own files (an earlier run stopped
        # before its split was written) is replaced; anything else is refused by make-data.
        rc = make_data.main(args + ["--overwrite"] + ([] if fv.progress else ["--quiet"]))
        if rc:
            raise UsageError(f"make-data failed with status {rc}")
        with open(stamp, "w", encoding="utf-8") as f:
            json.dump(args, f)
    config.data.root = data_root
    if fv.steps > 0:
        config.num_train_steps = fv.steps
    print(f"[2/4] training {config.name} -> {run_dir}")
    train.train_and_evaluate(config, run_dir, progress=fv.progress)
    print(f"[3/4] evaluating test split ({fv.protocols}) against the baselines")
    protocols = [p.strip() for p in fv.protocols.split(",") if p.strip()]
    summary = evaluate.evaluate_workdir(run_dir, split=config.data.test_split, protocols=protocols,
                                        num_panels=fv.num_panels, out_dir=report_dir, progress=fv.progress)
    print(f"[4/4] report -> {report_dir}/README.md")
    lines = ["# tofjax demo report", "",
             f"Config `{config.name}`: {config.data.height}x{config.data.width} images, "
             f"{config.data.num_points} points, batch {config.batch_size}, "
             f"{config.num_train_steps if config.num_train_steps > 0 else 'all'} steps; "
             f"data {fv.sequences} synthetic sequences x {fv.frames} frames.", ""]
    if _plot_training(run_dir, os.path.join(report_dir, "training.png")):
        lines += ["![training curve](training.png)", ""]
    for protocol, item in summary.items():
        sub = f"{config.data.test_split}_{protocol}"
        lines += [report.markdown_table(item["results"], f"{config.data.test_split} / {protocol}"),
                  f"![REL by depth range]({sub}/rel_by_range.png)", ""]
        lines += [f"![panel]({os.path.relpath(p, report_dir)})" for p in item["paths"]["panels"]] + [""]
    with open(os.path.join(report_dir, "README.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    for protocol, item in summary.items():
        print(report.markdown_table(item["results"], protocol))
    return 0
