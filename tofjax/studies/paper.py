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
