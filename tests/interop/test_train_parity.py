"""One training step against the torch reference's (fixtures/*_train_step.npz and its _fp64 twin)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import FIXTURES, REFERENCE_IO, REFERENCE_STATE_DICT
from tofjax.commands import parity
from tofjax.interop import train_parity

TRAIN_STEP = FIXTURES / "ref_b1_128x160_seed0_train_step.npz"


def test_train_step_command_passes_on_the_shared_fixture(shared_dir, capsys):
    """loss, every gradient, the BatchNorm statistics and the AdamW step, jitted float32."""
    code = parity.main(["--state-dict", str(REFERENCE_STATE_DICT), "--io", str(REFERENCE_IO),
                        "--train-step", str(TRAIN_STEP)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "judged against the float64 reference" in out and "PASS" in out
    assert "grad   encoder" in out and "adamw  decoder" in out


@pytest.fixture(scope="module")
def fixture_files(shared_dir):
    ts = train_parity.load_npz(str(TRAIN_STEP), "train-step fixture")
    ref64 = train_parity.load_npz(train_parity.fp64_path(str(TRAIN_STEP)), "float64")
    return ts, ref64


def _as_tofjax_output(ts, ref64):
    """The reference's own float32 step in the shape run_step returns (torch names), with the
    CoordAtt tensors under tofjax's single name."""
    grads = {k[5:]: v for k, v in ts.items() if k.startswith("grad/")}
    stats = {k[11:]: v for k, v in ts.items() if k.startswith("bn_running/")}
    params = {k[12:]: v for k, v in ts.items() if k.startswith("adamw_step1/")}
    return float(ts["loss"]), grads, stats, params


def test_judge_accepts_the_references_own_float32_step(fixture_files):
    ts, ref64 = fixture_files
    rows = train_parity.judge(ts, ref64, *_as_tofjax_output(ts, ref64))
    assert all(r.ok for r in rows), [r for r in rows if not r.ok][:3]
    assert {r.kind for r in rows} == {"loss", "grad", "bn", "adamw"}


def test_judge_catches_a_wrong_gradient_statistic_and_step(fixture_files):
    ts, ref64 = fixture_files
    loss, grads, stats, params = _as_tofjax_output(ts, ref64)
    name = "encoder.rgbd_fusion2.0.ca.fc.0.weight"
    grads = dict(grads, **{name: grads[name] * 1.01})                    # 1 % off
    bn = "encoder.rgbd_fusion2.0.bn1.running_var"
    stats = dict(stats, **{bn: stats[bn] * (1 + 1e-3)})                 # biased instead of unbiased-like
    lr = float(ts["lr_step1"])
    params = dict(params, **{name: params[name] + 3 * lr})              # moved the wrong way
    rows = {(r.kind, r.name): r for r in train_parity.judge(ts, ref64, loss * (1 + 1e-5), grads,
                                                            stats, params)}
    assert not rows[("loss", "loss")].ok
    assert not rows[("grad", name)].ok and not rows[("adamw", name)].ok
    assert not rows[("bn", bn)].ok
    assert rows[("grad", "decoder.dep_dec0.0.weight")].ok


def test_train_step_bad_input_is_one_line(shared_dir, tmp_path, capsys):
    bogus = tmp_path / "ts.npz"
    np.savez(bogus, loss=np.float32(1.0))
    code = parity.main(["--state-dict", str(REFERENCE_STATE_DICT), "--io", str(REFERENCE_IO),
                        "--train-step", str(bogus)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "not a train-step fixture" in err and "ts.npz" in err
