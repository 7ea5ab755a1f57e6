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


def test_own_spread_widens_a_tolerance_and_its_ceiling_refuses(fixture_files):
    """tofjax's own float32 spread: 4 x spread where it exceeds 4 x the reference's error; a
    spread above the ceiling fails the tensor whatever its error; no spread, no change."""
    ts, ref64 = fixture_files
    loss, grads, stats, params = _as_tofjax_output(ts, ref64)
    name, other = "encoder.rgbd_fusion2.0.ca.fc.0.weight", "decoder.dep_dec0.0.weight"
    scale = float(np.abs(ref64[f"grad/{name}"]).max())
    own = 1e-2  # of the tensor's largest value: 4e-2 allowed, 10x 4 x the reference's 4.3e-4
    spread = {name: np.full_like(grads[name], own * scale)}
    off = lambda f: dict(grads, **{name: ref64[f"grad/{name}"] * f})   # noqa: E731
    rows = lambda g, s: {(r.kind, r.name): r for r in train_parity.judge(ts, ref64, loss, g, stats, params, s)}  # noqa: E731
    assert not rows(off(1.01), None)[("grad", name)].ok                 # the reference's rule alone
    widened = rows(off(1.01), spread)[("grad", name)]
    assert widened.ok and widened.tolerance == pytest.approx(4 * own)
    assert not rows(off(1.05), spread)[("grad", name)].ok               # beyond 4 x spread
    assert rows(off(1.01), spread)[("grad", other)].tolerance == rows(off(1.01), None)[("grad", other)].tolerance
    too_wide = {name: np.full_like(grads[name], 2 * train_parity.OWN_SPREAD_CEILING * scale)}
    refused = rows(grads, too_wide)[("grad", name)]
    assert not refused.ok and "does not determine" in refused.note


def test_one_ulp_moves_move_float32_leaves_by_one_ulp_only():
    params = {"a": {"w": np.linspace(-2, 3, 1001, dtype=np.float32)}, "n": np.arange(4)}
    moved = train_parity.one_ulp_moves(params, 1)
    w, m = params["a"]["w"], moved["a"]["w"]
    up, down = m == np.nextafter(w, np.float32(np.inf)), m == np.nextafter(w, np.float32(-np.inf))
    assert m.dtype == np.float32 and np.all(up ^ down) and 0.4 < up.mean() < 0.6
    assert np.array_equal(moved["n"], params["n"])
    assert np.array_equal(train_parity.one_ulp_moves(params, 1)["a"]["w"], m)   # a seed, not hidden state
