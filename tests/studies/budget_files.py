"""The files experiments/variance_budget.py reads, for its tests: committed cell records per
machine, and the large test set's split."""

from __future__ import annotations

import json


def write_budget_files(results, root, records_by_machine: dict, scenes, frames: int) -> None:
    """results/cells/<machine>/<source>/<row>/seed_<s>.json for every record, and the split of
    root/data/test_large (`frames` records per scene, in order)."""
    for machine, records in records_by_machine.items():
        for r in records:
            path = results / "cells" / machine / r["source"] / r["row"] / f"seed_{r['seed']}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(r))
    split = {"test": [{"rgb_name": f"{s}/color/{f:06d}.png", "gt_name": "x", "guide_name": "x"}
                      for s in scenes for f in range(frames)], "train": [], "val": []}
    (root / "data" / "test_large").mkdir(parents=True)
    (root / "data" / "test_large" / "split.json").write_text(json.dumps(split))
