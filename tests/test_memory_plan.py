"""experiments/memory_plan.py without compiling: the activations the train step's gradient
keeps (the vjp's residuals, shapes only) fall with block rematerialisation and with bfloat16,
and grow with the batch; the table says which settings fit a device."""

from __future__ import annotations

import importlib.util
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def plan():
    spec = importlib.util.spec_from_file_location("memory_plan", os.path.join(REPO, "experiments", "memory_plan.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_saved_activations_follow_remat_dtype_and_batch(plan):
    saved = {(b, r, d): plan.saved_for_backward(*plan.setting_inputs(48, 64, b, r, d, 64))
             for b, r, d in [(1, "none", "float32"), (2, "none", "float32"), (1, "blocks", "float32"),
                             (1, "none", "bfloat16")]}
    one = saved[(1, "none", "float32")]
    assert one > 1e6
    assert saved[(1, "blocks", "float32")] < 0.8 * one
    assert saved[(1, "none", "bfloat16")] < 0.8 * one
    assert 1.7 * one < saved[(2, "none", "float32")] < 2.1 * one  # activations scale with the batch
    row = {"size": "48x64", "batch": 1, "remat": "none", "dtype": "float32", "params": 30e6, "optimizer": 60e6,
           "batch_stats": 0.0, "input_batch": 0.0, "saved_for_backward": 10e9,
           "compiled": {"temp": 20e9, "peak_estimate": 20e9}}
    assert plan.lower_bound(row) == pytest.approx(10.12e9)
    md = plan.markdown([row])
    assert "| 48x64 | 1 | none | float32 | 30.0 | 60.0 | 10.00 | 20.00 | 20.00 | 10.12 |" in md
    assert md.rstrip().endswith("| no / yes | yes / yes |")
