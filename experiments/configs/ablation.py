"""The paper's ablation rows A-F as variants of laser_tof.py.

Use: `--config experiments/configs/ablation.py:C`. The row's switches come from
tofjax.models.toformer.ABLATION_ROWS, so the model and the table can never disagree.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _base import base_config  # noqa: E402

ROWS = ("A", "B", "C", "D", "E", "F")


def get_config(row: str = "F"):
    row = (row or "F").upper()
    if row not in ROWS:
        raise ValueError(f"ablation.py: unknown row {row!r}; use one of {', '.join(ROWS)}")
    from tofjax.models.toformer import ABLATION_ROWS  # imported late: loading jax is slow

    c = base_config()
    c.name = f"ablation_{row}"
    for key, value in ABLATION_ROWS[row].items():
        if key not in c.model:
            raise ValueError(f"ablation.py: ABLATION_ROWS[{row!r}] sets unknown model field {key!r}")
        c.model[key] = value
    return c
