"""The ml_collections configs (each file a `get_config()`), shipped inside the package so that an
installed tofjax finds them: `--config laser_tof` names one of these, `--config path/to/file.py`
any other file. `experiments/configs` in the repository is a link to this folder.

Config files are loaded by path (ml_collections' config_flags), not imported as modules.
"""

from __future__ import annotations

import os

CONFIG_DIR = os.path.dirname(os.path.abspath(__file__))


def packaged(name: str) -> str | None:
    """`laser_tof`, `laser_tof.py` or `sweeps/ablation` -> the packaged file's path (None if no
    such config ships with tofjax)."""
    rel = name if name.endswith(".py") else name + ".py"
    path = os.path.join(CONFIG_DIR, rel)
    return path if os.path.isfile(path) and not os.path.basename(rel).startswith("_") else None


def names() -> list[str]:
    """The packaged configs, as `--config` accepts them."""
    return sorted(f[:-3] for f in os.listdir(CONFIG_DIR) if f.endswith(".py") and not f.startswith("_"))
