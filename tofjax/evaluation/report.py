"""Report artefacts: metrics JSON, markdown tables, PNG panels and the REL-by-range plot (Fig. 10)."""

from __future__ import annotations

import json
import os

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tofjax.evaluation import metrics


def markdown_table(results: dict, title: str | None = None) -> str:
    """results: {method: {"metrics": {...}, "num_samples": n}} -> a markdown table in paper units."""
    cols = [metrics.DISPLAY[k][0] for k in metrics.METRIC_NAMES]
    lines = [f"### {title}", ""] if title else []
    lines.append("| method | samples | " + " | ".join(cols) + " |")
    lines.append("| --- | ---: | " + " | ".join("---:" for _ in cols) + " |")
    for method, res in results.items():
        shown = metrics.display_metrics(res["metrics"])
        cells = [f"{shown[c]:.1f}" if "mm" in c or "1/km" in c else f"{shown[c]:.4f}" for c in cols]
        lines.append(f"| {method} | {res['num_samples']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2)


def plot_rel_by_range(results: dict, path: str, title: str = "REL by depth range") -> None:
    """One line per method: REL of the pixels whose GT lies in each 1 m bin (the paper's Fig. 10)."""
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=120)
    for method, res in results.items():
        bins = res["rel_by_range"]
        x = [0.5 * (b["lo_m"] + b["hi_m"]) for b in bins if b["rel"] is not None]
        y = [b["rel"] for b in bins if b["rel"] is not None]
        ax.plot(x, y, marker="o", ms=3, label=method)
    ax.set_xlabel("ground-truth depth [m]")
    ax.set_ylabel("REL")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_panels(panels: dict, out_dir: str, max_depth: float, prefix: str = "sample") -> list[str]:
    """One PNG per sample: RGB | sparse | prediction | GT | error map, one row per method.

    panels: {"rgb" (S,H,W,3), "sparse_depth"/"gt" (S,H,W,1), "pred/<method>" (S,H,W,1)}, metres.
    Depth colour scale is shared within a sample (0 .. max GT); errors |pred-gt| on valid GT only.
    """
    os.makedirs(out_dir, exist_ok=True)
    methods = [k.split("/", 1)[1] for k in panels if k.startswith("pred/")]
    paths = []
    for i in range(len(panels.get("gt", []))):
        gt = panels["gt"][i][..., 0]
        vmax = float(min(max(gt.max(), 1e-3), max_depth))
        fig, axes = plt.subplots(len(methods), 5, figsize=(12.5, 2.2 * len(methods) + 0.3),
                                 dpi=100, squeeze=False)
        for r, m in enumerate(methods):
            pred = panels[f"pred/{m}"][i][..., 0]
            err = np.where(gt > 0, np.abs(pred - gt), np.nan)
            sparse = np.where(panels["sparse_depth"][i][..., 0] > 0, panels["sparse_depth"][i][..., 0], np.nan)
            cells = [(np.clip(panels["rgb"][i], 0, 1), None, "RGB"),
                     (sparse, "turbo", "sparse input"), (pred, "turbo", f"prediction ({m})"),
                     (np.where(gt > 0, gt, np.nan), "turbo", "GT"), (err, "magma", "|error| [m]")]
            for c, (img, cmap, name) in enumerate(cells):
                ax = axes[r, c]
                if cmap is None:
                    ax.imshow(img)
                else:
                    top = max(np.nanmax(err) if np.isfinite(err).any() else 1.0, 1e-3) if c == 4 else vmax
                    im = ax.imshow(img, cmap=cmap, vmin=0, vmax=top)
                    if c == 4:
                        fig.colorbar(im, ax=ax, fraction=0.046)
                ax.set_title(name, fontsize=8)
                ax.axis("off")
        fig.tight_layout()
        path = os.path.join(out_dir, f"{prefix}_{i:03d}.png")
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def write_eval_report(out_dir: str, results: dict, panels: dict, *, title: str, max_depth: float,
                      meta: dict | None = None) -> dict[str, str]:
    """metrics.json, metrics.md, rel_by_range.png and panels/*.png under out_dir. Returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {"json": os.path.join(out_dir, "metrics.json"), "markdown": os.path.join(out_dir, "metrics.md"),
             "rel_plot": os.path.join(out_dir, "rel_by_range.png")}
    shown = {m: {**metrics.display_metrics(r["metrics"]), "samples": r["num_samples"]} for m, r in results.items()}
    write_json(paths["json"], {"meta": meta or {}, "results": results, "display": shown})
    with open(paths["markdown"], "w", encoding="utf-8") as f:
        f.write(markdown_table(results, title))
    plot_rel_by_range(results, paths["rel_plot"], title=f"REL by depth range ({title})")
    paths["panels"] = save_panels(panels, os.path.join(out_dir, "panels"), max_depth)
    return paths


def plot_training_curve(workdir: str, path: str) -> bool:
    """train.jsonl's loss (and val.jsonl's RMSE) against the step, to `path`; False without logs."""
    from tofjax.logging_utils import read_jsonl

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


def write_run_report(report_dir: str, run_dir: str, config, summary: dict, *, title: str, data_note: str) -> str:
    """report_dir/README.md: the run's config line, its training curve and each protocol's table,
    REL-by-range plot and panels (`summary` from tofjax.evaluation.evaluate.evaluate_workdir)."""
    lines = [f"# {title}", "",
             f"Config `{config.name}`: {config.data.height}x{config.data.width} images, "
             f"{config.data.num_points} points, batch {config.batch_size}, "
             f"{config.num_train_steps if config.num_train_steps > 0 else 'all'} steps; {data_note}.", ""]
    if plot_training_curve(run_dir, os.path.join(report_dir, "training.png")):
        lines += ["![training curve](training.png)", ""]
    for protocol, item in summary.items():
        sub = f"{config.data.test_split}_{protocol}"
        lines += [markdown_table(item["results"], f"{config.data.test_split} / {protocol}"),
                  f"![REL by depth range]({sub}/rel_by_range.png)", ""]
        lines += [f"![panel]({os.path.relpath(p, report_dir)})" for p in item["paths"]["panels"]] + [""]
    path = os.path.join(report_dir, "README.md")
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    return path
