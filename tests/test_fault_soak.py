"""CI's short version of the fault-injection soak (experiments/fault_soak.py, figures in
docs/RELIABILITY.md): real processes killed at random moments, then compared with an undisturbed
run. `train`: one SIGKILL of `tofjax train`, restarted: the final state and losses are the
undisturbed run's, bit for bit. The SIGTERM series is not run here (~60 s): a SIGTERM stops
training at a step boundary with a checkpoint, and tests/test_preemption.py checks that resume bit
for bit in one and in two processes (the same training loop and checkpointing, with the stand-in
model). The programs come from the session's compilation cache.
The sweep soak (3 workers, one SIGKILLed and
replaced) is not run here: it takes ~6 minutes, and tests/test_sweep.py SIGKILLs a sweep worker
mid-cell and checks the takeover; `python experiments/fault_soak.py sweep --short` runs it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOAK = os.path.join(REPO, "experiments", "fault_soak.py")


def _soak(what: str, out) -> dict:
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(out / "xla"))  # conftest's
    proc = subprocess.run([sys.executable, SOAK, what, "--short", "--seed", "1", "--out", str(out),
                           "--cache", cache, "--signals", "SIGKILL"],
                          cwd=REPO, capture_output=True, text=True, timeout=2400)
    assert os.path.exists(out / "fault_soak.json"), proc.stderr[-3000:]
    with open(out / "fault_soak.json") as f:
        result = json.load(f)
    assert proc.returncode == 0, (proc.stdout[-2000:], json.dumps(result)[:3000])
    return result


@pytest.mark.slow
def test_training_killed_and_restarted_ends_bit_for_bit(tmp_path):
    result = _soak("train", tmp_path)["train"]
    assert [s["signal"] for s in result["series"]] == ["SIGKILL"]
    for series in result["series"]:
        assert len(series["kills"]) == 1 and series["ok"], series
        assert any(len(run["exit_statuses"]) > 1 for run in series["runs"])  # really interrupted
