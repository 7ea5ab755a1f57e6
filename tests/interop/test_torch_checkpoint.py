"""Torch checkpoints are read as data: a planted payload is refused in one line and never runs;
a genuine torch.save file of the reference's layout reads, with or without torch installed."""

from __future__ import annotations

import argparse
import collections
import os
import pickle
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest

from tests.conftest import REFERENCE_STATE_DICT
from tofjax.commands import convert
from tofjax.errors import InputError, MissingExtraError
from tofjax.interop import torch_checkpoint, torch_convert

GENUINE = Path(__file__).parent / "data" / "reference_style_checkpoint.pt"  # torch.save, see its script


class _Payload:
    """Unpickling this runs a shell command that creates `marker`."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _torch_zip(path: Path, obj) -> Path:
    """`obj` pickled into torch.save's zip layout (no tensors needed for a payload)."""
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{path.stem}/data.pkl", pickle.dumps(obj, protocol=2))
        z.writestr(f"{path.stem}/byteorder", "little")
        z.writestr(f"{path.stem}/version", "3\n")
    return path


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "PWNED"
    yield m
    assert not m.exists(), "the payload ran"


def test_a_planted_payload_is_refused_in_one_line(tmp_path, marker):
    payload = _torch_zip(tmp_path / "model_00080.pt", {"net": {}, "args": _Payload(marker)})
    with pytest.raises(InputError) as info:
        torch_checkpoint.load(str(payload))
    msg = str(info.value)
    assert "\n" not in msg and str(payload) in msg
    assert f"{os.system.__module__}.system" in msg  # the type it asked for (posix.system)


def test_the_convert_command_refuses_it_and_writes_nothing(tmp_path, marker, capsys):
    payload = _torch_zip(tmp_path / "model_00080.pt", {"net": {}, "args": _Payload(marker)})
    out = tmp_path / "runs" / "x"
    assert convert.main(["--torch", str(payload), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "refused" in err and str(payload) in err
    assert not out.exists()


@pytest.mark.parametrize("planted", ["legacy", "torch_save"])
def test_payloads_in_other_containers_are_refused(tmp_path, marker, planted):
    """A plain pickle (torch's legacy format) and a payload written by torch.save itself."""
    path = tmp_path / "model.pth"
    obj = {"net": {}, "args": _Payload(marker)}
    if planted == "legacy":
        path.write_bytes(pickle.dumps(obj, protocol=2))
    else:
        torch = pytest.importorskip("torch", reason="writes the payload with torch.save")
        torch.save(obj, path)
    with pytest.raises((InputError, MissingExtraError)) as info:
        torch_convert.load_state_dict(str(path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_other_refusals_name_what_is_wrong(tmp_path):
    for obj, needle in [({"x": collections.defaultdict(list)}, "collections.defaultdict"),
                        ({"x": argparse.ArgumentParser}, "argparse.ArgumentParser")]:
        with pytest.raises(InputError, match=needle):
            torch_checkpoint.load(str(_torch_zip(tmp_path / "c.pt", obj)))
    # A tensor whose size and stride reach past its storage (arbitrary memory through a view):
    # _rebuild_tensor_v2(<storage "0" of 2 floats>, offset 0, size (16,), stride (1,), False, ()).
    bad = tmp_path / "oob.pt"
    body = (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n("
            b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x02tQ"
            b"K\x00K\x10\x85K\x01\x85\x89)tR.")
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("oob/data.pkl", body)
        z.writestr("oob/data/0", np.zeros(2, np.float32).tobytes())
    with pytest.raises(InputError, match="reaching element 15 of a storage of 2"):
        torch_checkpoint.load(str(bad))
    broken = tmp_path / "broken.pt"
    broken.write_bytes(GENUINE.read_bytes()[:3000])
    with pytest.raises(InputError, match="broken.pt"):
        torch_convert.load_state_dict(str(broken))


def test_a_genuine_reference_checkpoint_reads_without_torch():
    obj = torch_checkpoint.load(str(GENUINE))
    assert set(obj) == {"net", "args", "optimizer", "scheduler", "amp"}
    net = obj["net"]
    np.testing.assert_array_equal(net["module.encoder.conv.weight"],
                                  np.arange(108, dtype=np.float32).reshape(4, 3, 3, 3) / np.float32(100))
    np.testing.assert_array_equal(net["module.encoder.conv.bias"], np.float32([0.5, -0.5, 1.5, -1.5]))
    assert net["module.encoder.bn.num_batches_tracked"].dtype == np.int64
    assert int(net["module.encoder.bn.num_batches_tracked"]) == 80
    np.testing.assert_array_equal(net["module.decoder.half"], np.arange(6, dtype=np.float16) / 4)
    assert net["module.decoder.bf16"].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(net["module.decoder.bf16"].astype(np.float32), np.arange(6) / 4)
    base = np.arange(24, dtype=np.float32).reshape(4, 6)
    np.testing.assert_array_equal(net["module.decoder.view"], base[1:, ::2])
    assert isinstance(obj["args"], argparse.Namespace) and obj["args"].lr == 1.5e-4
    assert obj["args"].betas == (0.9, 0.999)
    assert obj["scheduler"]["milestones"] == collections.Counter({28: 1, 36: 1, 48: 1, 60: 1, 72: 1})
    assert obj["optimizer"]["param_groups"][0]["params"] == [0, 1]
    assert obj["optimizer"]["state"][0]["exp_avg"].shape == (4, 3, 3, 3)
    assert obj["amp"]["loss_scaler0"]["loss_scale"] == 65536.0
    # Through the state-dict reader: 'net', DataParallel prefix dropped.
    sd = torch_convert.load_state_dict(str(GENUINE))
    assert "encoder.conv.weight" in sd and "module.encoder.conv.weight" not in sd


def test_it_reads_what_torch_reads():
    torch = pytest.importorskip("torch", reason="compares with torch.load")
    ours = torch_checkpoint.load(str(GENUINE))
    theirs = torch.load(GENUINE, weights_only=False)  # our own committed file
    for k, v in theirs["net"].items():
        np.testing.assert_array_equal(ours["net"][k].astype(np.float32), v.float().numpy())
    for k in ("exp_avg", "exp_avg_sq", "step"):
        np.testing.assert_array_equal(ours["optimizer"]["state"][1][k], theirs["optimizer"]["state"][1][k].numpy())
    assert vars(ours["args"]) == vars(theirs["args"]) and ours["scheduler"] == theirs["scheduler"]


def test_a_full_reference_checkpoint_converts(tmp_path, shared_dir):
    """The reference's whole state dict in main.py's save_full layout -> tofjax convert."""
    torch = pytest.importorskip("torch", reason="writes the checkpoint with torch.save")
    state_dict = torch_convert.load_state_dict(str(REFERENCE_STATE_DICT))
    net = collections.OrderedDict((f"module.{k}", torch.from_numpy(np.array(v))) for k, v in state_dict.items())
    path = tmp_path / "model_00080.pt"
    torch.save({"net": net, "args": argparse.Namespace(lr=1.5e-4, epochs=80, milestones=[28, 36]),
                "optimizer": {"state": {}, "param_groups": [{"lr": 1.5e-4, "params": [0]}]},
                "scheduler": {"milestones": collections.Counter({28: 1}), "gamma": 0.5},
                "amp": collections.OrderedDict(loss_scaler0={"loss_scale": 1.0})}, path)
    loaded = torch_convert.load_state_dict(str(path))
    assert set(loaded) == set(state_dict)
    for k in state_dict:
        np.testing.assert_array_equal(loaded[k], state_dict[k])
    assert convert.main(["--torch", str(path), "--out", str(tmp_path / "run")]) == 0


def test_a_long_key_mismatch_is_summarised(tmp_path, capsys):
    bad = tmp_path / "partial.npz"
    np.savez(bad, **{f"encoder.extra{i}.weight": np.zeros(1, np.float32) for i in range(30)})
    with pytest.raises(InputError) as info:
        torch_convert.load_reference_variables(str(bad), torch_convert_cfg())
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 800, msg
    assert "missing 509 (decoder." in msg  # every tensor of the model
    assert "unexpected 30 (encoder.extra0.weight, encoder.extra1.weight" in msg
    assert f"tofjax convert --torch {bad} --keys" in msg
    assert convert.main(["--torch", str(bad), "--keys"]) == 1
    listed = capsys.readouterr().out.splitlines()
    assert "unexpected: 30" in listed and sum(line.startswith("  encoder.extra") for line in listed) == 30


def test_npz_files_never_unpickle(tmp_path, marker):
    path = tmp_path / "objects.npz"
    np.savez(path, w=np.array([_Payload(marker)], dtype=object))
    with pytest.raises(InputError, match="objects.npz"):
        torch_convert.load_state_dict(str(path))


def torch_convert_cfg():
    from tofjax.models.toformer import model_config

    return model_config()
