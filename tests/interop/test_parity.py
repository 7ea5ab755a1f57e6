"""Parity with the torch reference's golden forward pass (../shared/reference/fixtures)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import REFERENCE_IO, REFERENCE_STATE_DICT
from tofjax.commands import parity as parity_cmd
from tofjax.interop import parity
from tofjax.interop.torch_convert import load_reference_variables
from tofjax.models.toformer import model_config

INTERMEDIATES = ("enc_0", "enc_1", "enc_2", "enc_3", "enc_4", "branch3d", "pred_init",
                 "pred_2", "pred_4", "guide", "conf")


@pytest.fixture(scope="module")
def reference(shared_dir):
    io = parity.load_io(str(REFERENCE_IO))
    cfg = model_config()
    variables = load_reference_variables(str(REFERENCE_STATE_DICT), cfg)
    return io, cfg, variables


@pytest.fixture(scope="module")
def fed_run(reference):
    io, cfg, variables = reference
    return parity.run_model(variables, cfg, parity.io_to_batch(io),
                            tuple(io[k] for k in parity.KNN_KEYS))


def test_every_tensor_matches_with_reference_knn(reference, fed_run):
    io, _, _ = reference
    for name in INTERMEDIATES:
        ref = io[name]
        assert fed_run[name].shape == ref.shape, name
        scale = max(1.0, float(np.abs(ref).max()))
        err = float(np.abs(fed_run[name] - ref).max()) / scale
        assert err < 1e-4, f"{name}: {err:.2e}"
    assert float(np.abs(fed_run["pred"] - io["pred"]).max()) < 1e-3


def test_own_knn_differs_only_at_kth_distance_ties(reference, fed_run):
    io, cfg, _ = reference
    for i, key in enumerate(parity.KNN_KEYS, 1):
        differ, not_tie = parity.knn_agreement(fed_run[f"knn_features_{i}"], io[key], cfg.knn_k)
        assert not_tie == 0, f"{key}: {not_tie} of {differ} differing sets are not ties"
        assert differ < 0.1 * io[key].shape[1]  # ties are the exception, not the rule


def test_tie_check_catches_a_wrong_neighbour(reference, fed_run):
    io, cfg, _ = reference
    wrong = io["knn_idx_2"].copy()
    wrong[0, 7, -1] = int(np.argmax(np.sum((fed_run["knn_features_2"][0]
                                            - fed_run["knn_features_2"][0, 7]) ** 2, -1)))
    _, not_tie = parity.knn_agreement(fed_run["knn_features_2"], wrong, cfg.knn_k)
    assert not_tie >= 1


def test_parity_command_own_knn_passes(shared_dir, capsys):
    code = parity_cmd.main(["--state-dict", str(REFERENCE_STATE_DICT), "--io", str(REFERENCE_IO)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "knn_idx_1" in out and "sets differ" in out and out.strip().endswith("PASS")
    for name in INTERMEDIATES + ("pred",):
        assert name in out


def test_parity_command_fails_on_wrong_tensors(shared_dir, tmp_path, capsys):
    io = dict(np.load(REFERENCE_IO))
    io["enc_0"] = io["enc_0"] + 1e-2
    for key in parity.KNN_KEYS + ("enc_1", "enc_2", "enc_3", "enc_4", "branch3d"):
        io.pop(key)  # keep the run short: no kNN fed, no downstream rows
    path = tmp_path / "io.npz"
    np.savez(path, **io)
    code = parity_cmd.main(["--state-dict", str(REFERENCE_STATE_DICT), "--io", str(path)])
    out = capsys.readouterr().out
    assert code == 1
    assert "enc_0" in out and "FAIL" in out


def test_parity_command_bad_input_is_one_line(tmp_path, capsys):
    np.savez(tmp_path / "io.npz", rgb=np.zeros((1, 3, 32, 32), np.float32))
    code = parity_cmd.main(["--state-dict", str(tmp_path / "none.npz"), "--io", str(tmp_path / "io.npz")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "missing input arrays" in err and len(err.splitlines()) == 1


def test_batch_of_two_matches_per_sample(reference):
    """The fixture twice in one batch (the second with its points in reverse order and the
    reference's neighbour indices remapped): both samples reproduce the reference."""
    io, cfg, variables = reference
    n = io["pc"].shape[2]
    rev = np.arange(n)[::-1]
    inverse = np.argsort(rev)
    io2 = {k: np.concatenate([io[k], io[k]], 0) for k in ("rgb", "dep")}
    io2["pc"] = np.concatenate([io["pc"], io["pc"][:, :, rev]], 0)
    knn = tuple(np.concatenate([io[k], inverse[io[k][:, rev]]], 0) for k in parity.KNN_KEYS)
    out = parity.run_model(variables, cfg, parity.io_to_batch(io2), knn)
    for b in range(2):
        for name in ("branch3d", "enc_4", "pred"):
            scale = max(1.0, float(np.abs(io[name]).max()))
            tol = 1e-3 if name == "pred" else 1e-4 * scale
            assert float(np.abs(out[name][b] - io[name][0]).max()) < tol, (b, name)
