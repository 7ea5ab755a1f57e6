"""Data parallelism with the real ToFormer: one train step on 4 fake CPU devices equals the same
step on 1 device for the same global batch, to within what float32 rounding does to that step on
the machine that runs the test, and three planted data-parallel bugs fail the same judgement.

The bound is not a number observed on one machine (it was 1e-5, set on Intel Xeons, and an AVX2
AMD EPYC failed it at 5.7e-5): tests/dp_step_check.py runs the 1-device step on the same batch
in 4 sample orders, mathematically the same step summed in other orders, and `noise` is the
largest distance between two of them. The 4-device step is another summation order, so its
distance from the 1-device step must stay within a few times that (K, with a floor of 8 ulp for
scalars whose reorderings happen to round alike).

Figures on a 2-core Intel Xeon (relative L2 distances; noise / 4-device step / planted bugs):
loss 8e-8 / 0 / 1.2e-3; BatchNorm statistics 3.9e-7 / 3.7e-7 / 2.5e-2 to 4.7e-2; gradient
1.7e-3 / 1.1e-4 / 0.64 to 0.86. With --xla_cpu_max_isa=AVX2 the reorderings' gradient-norm
noise is 9.9e-5, above the 5.7e-5 at which the old fixed bound failed on an AMD EPYC."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import xla_flags_with_devices

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECK = os.path.join(REPO, "tests", "dp_step_check.py")
# The 4-device step may be this many times farther from the 1-device step than the farthest of
# the 6 pairs of reorderings (same kind of rounding; the max of 6 draws is already a high one).
K = 4.0
# Scalars (the loss) whose 4 reorderings may all round alike: the loss is a mean over N ~ 6k
# pixels x 3 scales, and a pairwise float32 sum of N terms rounds by up to ~log2(N) / 2 ulp.
FLOOR = 8 * 2.0**-23
# Above this the step itself is chaotic in float32 on this machine and the comparison says nothing.
NOISE_CEILING = 1e-2


def failures(result: dict, variant: str) -> list[str]:
    """What makes `variant` differ from the 1-device step by more than float32 noise."""
    got, noise = result["variants"][variant], result["noise"]
    out = [f"{q}: {got[q]:.3g} > {K:g} x noise {n:.3g}" for q, n in noise.items() if got[q] > K * n + FLOOR]
    # AdamW's first update is lr * m / (sqrt(v) + eps) with |m| / sqrt(v) <= 1: two equivalent
    # steps move a weight at most 2 lr apart (where g is float32 noise around 0 and its sign
    # differs); 1e-6 covers the rounding of weights up to |w| ~ 8.
    if got["params_max_abs"] > 2 * result["lr"] + 1e-6:
        out.append(f"params moved {got['params_max_abs']:.3g} apart > 2 lr = {2 * result['lr']:.3g}")
    return out


@pytest.fixture(scope="module")
def result():
    env = {**os.environ, "XLA_FLAGS": xla_flags_with_devices(4), "PYTHONPATH": REPO}
    proc = subprocess.run([sys.executable, CHECK, "no_grad_mean", "local_batchnorm", "wrong_split"], env=env,
                          cwd=REPO, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_four_devices_equal_one_within_float32_noise_and_planted_bugs_do_not(result):
    # One test, not four: the check compiles the full model five times, once for all.
    assert result["n_stats"] > 100  # every BatchNorm's mean and var
    for q, n in result["noise"].items():
        assert n < NOISE_CEILING, (q, result["noise"])
    assert failures(result, "correct") == [], result
    for bug in ("no_grad_mean", "local_batchnorm", "wrong_split"):
        found = failures(result, bug)
        assert found, (bug, result)
        # ... by orders of magnitude on the loss or the BatchNorm statistics, not at the margin.
        margin = max(result["variants"][bug][q] / (K * result["noise"][q] + FLOOR) for q in ("loss", "batch_stats"))
        assert margin > 100, (bug, margin, result)


def test_the_judgement_itself():
    """`failures` on made-up figures: within K x noise passes, beyond it fails, as does a
    weight moved more than 2 lr."""
    noise = {"loss": 1e-7, "grad": 1e-3}
    base = {"noise": noise, "lr": 1e-5, "variants": {}}
    base["variants"]["ok"] = {"loss": 0.0, "grad": 3.9e-3, "params_max_abs": 2e-5}
    base["variants"]["grad"] = {"loss": 0.0, "grad": 4.1e-3 + FLOOR, "params_max_abs": 2e-5}
    base["variants"]["moved"] = {"loss": 0.0, "grad": 1e-3, "params_max_abs": 2.2e-5}
    assert failures(base, "ok") == []
    assert [f.split(":")[0] for f in failures(base, "grad")] == ["grad"]
    assert failures(base, "moved")[0].startswith("params moved")
