"""The paper's numbers a study compares with, inside the package.

Transcribed from "ToFormer: Towards Large-scale Scenario Depth Completion for Lightweight ToF
Camera" as `../shared/reference/PAPER_TABLES.md` gives them (its ablation table, the 3D-branch
interaction table and the SLAM table; LASER-ToF, 640x480, ToF&Visual input), so that an
installed tofjax writes the same study tables without that file. `tests/studies/test_paper.py`
checks them against the file where it exists. `read_tables(path)` reads a file of the same
layout instead (a user's own reference numbers).
"""

from __future__ import annotations

import os
import re
import sys

import numpy as np

# Ablation of the main components: row -> RMSE (mm), REL, GFLOPs at 640x480. The rows are not
# cumulative (tofjax.models.toformer.ABLATION_ROWS); F_sparse_to_dense is the 3D-branch
# interaction table's "sparse-to-dense (w/o JPP)" row (RMSE only).
ABLATION = {
    "A": {"rmse_mm": 957.15, "rel": 0.0541, "gflops": 417.73},
    "B": {"rmse_mm": 950.87, "rel": 0.0526, "gflops": 429.82},
    "C": {"rmse_mm": 942.23, "rel": 0.0525, "gflops": 495.40},
    "D": {"rmse_mm": 935.15, "rel": 0.0510, "gflops": 483.90},
    "E": {"rmse_mm": 936.39, "rel": 0.0522, "gflops": 440.52},
    "F": {"rmse_mm": 924.07, "rel": 0.0501, "gflops": 507.49},
    "F_sparse_to_dense": {"rmse_mm": 974.32, "rel": None},
}

# SLAM types and behaviours (zero-shot on the main table's checkpoint): label -> the tofjax
# protocol that simulates it (None: SuperPoint needs learned weights, not available offline).
SLAM = {
    "ORB-SLAM3": {"protocol": "tof_visual", "rmse_mm": 924.07, "mae_mm": 379.06},
    "VINS-Mono": {"protocol": "shi_tomasi", "rmse_mm": 1025.37, "mae_mm": 435.45},
    "SuperPoint-SLAM": {"protocol": None, "rmse_mm": 1000.62, "mae_mm": 408.71},
    "no backend optimisation": {"protocol": "no_ba", "rmse_mm": 1068.61, "mae_mm": 540.42},
    "tracking degradation, 50% visual points": {"protocol": "slam50", "rmse_mm": 946.88, "mae_mm": 393.34},
    "tracking degradation, 20% visual points": {"protocol": "slam20", "rmse_mm": 974.10, "mae_mm": 422.63},
    "no SLAM input (0% visual points)": {"protocol": "slam0", "rmse_mm": 1024.08, "mae_mm": 453.69},
}

# The paper's ordering claims from its ablation text: (claim, better row, worse row), "better"
# with the lower RMSE.
PAIRS = (
    ("3D branch helps without MXCA (D better than B)", "D", "B"),
    ("3D branch helps with MXCA (F better than E)", "F", "E"),
    ("SPN helps in the base model (B better than A)", "B", "A"),
    ("SPN helps with MXCA and 3D (F better than C)", "F", "C"),
    ("MXCA helps without 3D (E better than B)", "E", "B"),
    ("MXCA helps with 3D (F better than D)", "F", "D"),
    ("JPP helps (F better than F_sparse_to_dense)", "F", "F_sparse_to_dense"),
)


def tables() -> dict:
    """{"ablation": {row: {...}}, "slam": {label: {...}}}: the packaged numbers (copies)."""
    return {"ablation": {k: dict(v) for k, v in ABLATION.items()}, "slam": {k: dict(v) for k, v in SLAM.items()}}


def read_tables(path: str) -> dict:
    """The same structure read from a file laid out as PAPER_TABLES.md (its markdown tables);
    rows the file lacks are missing from the result."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    out: dict = {"ablation": {}, "slam": {}}
    for m in re.finditer(r"^\| ([A-F]) \|(?: [^|]+ \|){4} ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$", text, re.M):
        out["ablation"][m.group(1)] = {"rmse_mm": float(m.group(2)), "rel": float(m.group(3)),
                                       "gflops": float(m.group(4))}
    m = re.search(r"^\| sparse-to-dense \(w/o JPP\)[^|]*\| ([\d.]+) \|$", text, re.M)
    if m:
        out["ablation"]["F_sparse_to_dense"] = {"rmse_mm": float(m.group(1)), "rel": None}
    for label, row in SLAM.items():
        m = re.search(rf"^\| {re.escape(label)} \|[^|]*\| ([\d.]+) \| ([\d.]+) \|$", text, re.M)
        if m:
            out["slam"][label] = {"protocol": row["protocol"], "rmse_mm": float(m.group(1)),
                                  "mae_mm": float(m.group(2))}
    return out


def shared_tables_path() -> str:
    """../shared/reference/PAPER_TABLES.md beside the repository this package lives in (a
    checkout's; an installed tofjax has none)."""
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return os.path.join(os.path.dirname(here), "shared", "reference", "PAPER_TABLES.md")


# -- the paper's claims (PAIRS), checked on a sweep's table --


def paper_checks(summary: dict, protocol: str = "tof_visual", metric: str = "rmse") -> list[dict]:
    """The paper's claims on `protocol`'s RMSE, each a paired comparison over seeds (Holm over
    all of them): [{"claim", "holds" (on the means, in the claim's direction), "mean", "ci95",
    "p_t", "p_sign_flip", "p_holm", "verdict", "detectable", "seeds_needed", "detail"}] for the
    claims whose rows were run.

    "F has the lowest RMSE" is tested as F against the best other row; "SPN helps more with MXCA
    and 3D" as the per-seed (C - F) - (A - B); "F beats a fill" as F against the fill's score on
    the same inputs."""
    from tofjax.studies import paired as paired_stats
    from tofjax.studies.tables import cell_values, comparison_record, pairs_by_seed

    values = {e["row"]: cell_values(summary, e["row"], protocol, metric)
              for e in summary["rows"] if protocol in e["protocols"]}
    values = {r: v for r, v in values.items() if v}
    if not values:
        return []
    means = {r: float(np.mean(list(v.values()))) for r, v in values.items()}
    family = []

    def claim(text, a_vals, b_vals, expected, detail_rows, expected_by="the paper's"):
        a, b, seeds = pairs_by_seed(a_vals, b_vals)
        family.append({"claim": text, "a": a, "b": b, "seeds": seeds, "expected": expected,
                       "expected_by": expected_by, "rows": detail_rows})

    if "F" in values and len(values) > 1:
        best_other = min((r for r in values if r != "F"), key=means.get)
        claim(f"F has the lowest RMSE of all rows (F against the best other row, {best_other})",
              values["F"], values[best_other], "lower", ("F", best_other))
    for text, better, worse in PAIRS:
        if better in values and worse in values:
            claim(text, values[better], values[worse], "lower", (better, worse))
    if all(r in values for r in "ABCF"):
        seeds = sorted(set.intersection(*(set(values[r]) for r in "ABCF")))
        gain_full = {s: values["C"][s] - values["F"][s] for s in seeds}
        gain_plain = {s: values["A"][s] - values["B"][s] for s in seeds}
        claim("SPN helps more with MXCA and 3D (C - F larger than A - B)", gain_full, gain_plain,
              "higher", ("C - F", "A - B"))
    if "F" in values:
        for method in sorted(summary["baselines"].get(protocol, {})):
            fill = cell_values(summary, "F", protocol, metric, method)
            claim(f"F beats {method} fill", values["F"], fill, "lower", ("F", f"{method} fill"),
                  expected_by="the study's criterion")
    out = []
    for c in paired_stats.compare_family(family):
        rec = comparison_record(c)
        holds = rec["mean"] is not None and ((rec["mean"] < 0) == (c["expected"] == "lower")) and rec["mean"] != 0
        a_name, b_name = (f"({r})" if " " in r and " fill" not in r else r for r in c["rows"])
        out.append({"claim": c["claim"], "holds": holds, **rec,
                    "detail": f"{a_name} - {b_name} = {rec['mean'] * 1000:+.1f} mm" if rec["mean"] is not None
                    else "no common seeds"})
    return out


# -- the paper's numbers of a sweep config --

def paper_tables(config) -> dict:
    """{"ablation": {row: {"rmse_mm", "rel", ...}}, "slam": {label: {"protocol", "rmse_mm",
    "mae_mm"}}}: the numbers packaged in tofjax.studies.paper, or those of config.paper_tables,
    a file laid out as PAPER_TABLES.md ("" = the packaged ones); {} and a warning if it is missing."""
    path = config.get("paper_tables", "")
    if not path:
        return tables()
    if not os.path.exists(path):
        print(f"tofjax sweep: warning: {path}: not found; the paper's columns stay empty", file=sys.stderr)
        return {}
    out = read_tables(path)
    if len(out["ablation"]) < 7:
        print(f"tofjax sweep: warning: {path}: found the paper's numbers for rows "
              f"{sorted(out['ablation'])} only", file=sys.stderr)
    return out
