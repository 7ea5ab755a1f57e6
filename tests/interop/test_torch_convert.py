"""Reference state dict -> Flax variables: layouts, ignored keys, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import REFERENCE_STATE_DICT
from tofjax.interop import torch_convert
from tofjax.models.toformer import model_config


@pytest.fixture(scope="module")
def state_dict(shared_dir):
    return torch_convert.load_state_dict(str(REFERENCE_STATE_DICT))


def test_layouts(state_dict):
    v = torch_convert.convert_state_dict(state_dict, model_config())
    conv = state_dict["encoder.rgb_init.0.weight"]                       # (48, 3, 3, 3)
    np.testing.assert_array_equal(v["params"]["encoder"]["rgb_init"]["0"]["kernel"],
                                  conv.transpose(2, 3, 1, 0))
    dw = state_dict["encoder.stages.0.0.ddwconv.conv.weight"]           # (96, 1, 3, 3)
    np.testing.assert_array_equal(v["params"]["encoder"]["stages.0"]["0"]["ddwconv.conv"]["kernel"],
                                  dw[:, 0].transpose(1, 2, 0))
    lin = state_dict["encoder.stages.0.3.xca.qkv.weight"]               # (288, 96)
    np.testing.assert_array_equal(v["params"]["encoder"]["stages.0"]["3"]["xca"]["qkv"]["kernel"], lin.T)
    convt = state_dict["decoder.dec6.0.0.weight"]                       # (160, 96, 3, 3)
    np.testing.assert_array_equal(v["params"]["decoder"]["dec6"]["0"]["0"]["transposed_kernel"],
                                  convt.transpose(2, 3, 0, 1))
    np.testing.assert_array_equal(v["batch_stats"]["decoder"]["dec6"]["0"]["1"]["var"],
                                  state_dict["decoder.dec6.0.1.running_var"])
    n = sum(a.size for a in __import__("jax").tree_util.tree_leaves(v["params"]))
    assert n == 7_610_537


def test_known_unused_keys_are_ignored(state_dict):
    assert torch_convert.is_known_unused("decoder.dec2.1.conv1.weight", state_dict)
    assert torch_convert.is_known_unused("encoder.stages.2.4.norm.weight", state_dict)
    assert not torch_convert.is_known_unused("encoder.stages.2.5.norm.weight", state_dict)  # LGFI's
    assert torch_convert.is_known_unused("dyspn.alpha", state_dict)


def test_missing_unexpected_and_misshaped_keys_are_named(state_dict):
    bad = dict(state_dict)
    bad.pop("decoder.conv_disp1.conv.bias")
    bad["decoder.extra.weight"] = np.zeros(3, np.float32)
    bad["encoder.rgb_init.0.weight"] = np.zeros((48, 4, 3, 3), np.float32)
    with pytest.raises(ValueError) as info:
        torch_convert.convert_state_dict(bad, model_config(), source="bad.npz")
    msg = str(info.value)
    assert "bad.npz" in msg and "\n" not in msg
    assert "missing 1 (decoder.conv_disp1.conv.bias)" in msg
    assert "unexpected 1 (decoder.extra.weight)" in msg
    assert "mis-shaped 1 (encoder.rgb_init.0.weight (48, 4, 3, 3)" in msg


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        torch_convert.load_state_dict(str(tmp_path / "nope.npz"))
    (tmp_path / "w.txt").write_text("x")
    with pytest.raises(ValueError, match="unknown state-dict format"):
        torch_convert.load_state_dict(str(tmp_path / "w.txt"))
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="broken.npz"):
        torch_convert.load_state_dict(str(tmp_path / "broken.npz"))


def test_torch_checkpoint_with_net(state_dict, tmp_path):
    """A reference training checkpoint ({"net": state_dict, ...}, DataParallel prefixes), written
    by torch (tests/interop/test_torch_checkpoint.py reads a committed one without torch)."""
    torch = pytest.importorskip("torch", reason="the optional torch extra reads .pt files")
    net = {f"module.{k}": torch.from_numpy(np.array(v)) for k, v in state_dict.items()}
    path = tmp_path / "model_00080.pt"
    torch.save({"net": net, "epoch": 80}, path)
    loaded = torch_convert.load_state_dict(str(path))
    assert set(loaded) == set(state_dict)
    np.testing.assert_array_equal(loaded["decoder.dec6.0.0.weight"], state_dict["decoder.dec6.0.0.weight"])
