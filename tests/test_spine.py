"""The run's spine: which errors are shortened to one line, what the config exposes, where the
loader clips depth, and what inference restores. (The import layering: tests/test_layering.py.)"""

from __future__ import annotations

import os

import numpy as np
import pytest

from tofjax import errors
from tofjax.commands import train as train_cmd
from tofjax.commands.common import one_line_errors

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO = os.path.join(REPO, "experiments", "configs", "synthetic_demo.py")


@pytest.mark.parametrize("error, status", [(errors.ConfigError("config.a: bad"), 2),
                                           (errors.DataError("x.png: file not found"), 2),
                                           (errors.CheckpointError("ckpt: corrupt"), 2),
                                           (errors.CheckFailed("rows marked FAIL"), 1)])
def test_expected_errors_are_one_line(error, status, capsys):
    @one_line_errors("tofjax t")
    def main(argv):
        raise error

    assert main([]) == status
    assert capsys.readouterr().err.strip() == f"tofjax t: error: {error}"


@pytest.mark.parametrize("error", [ValueError("a bug deep inside"), FileNotFoundError("lib.so"),
                                   FloatingPointError("nan"), TypeError("shapes (3,) and (4,)")])
def test_anything_else_keeps_its_traceback(error):
    @one_line_errors("tofjax t")
    def main(argv):
        raise error

    with pytest.raises(type(error)):
        main([])


def test_expected_errors_are_still_the_builtins_callers_catch():
    assert issubclass(errors.ConfigError, ValueError) and issubclass(errors.DataError, ValueError)
    assert issubclass(errors.NonFiniteError, FloatingPointError)
    assert issubclass(errors.MissingExtraError, ImportError)


def test_every_model_field_is_a_config_field(capsys):
    from tofjax.models.toformer import model_config

    assert train_cmd.main(["--config", DEMO, "--config.model.dcn_modulation_init=0.5",
                           "--config.model.init=flax", "--config.model.drop_path_rate=0.1",
                           "--print_config"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "model.dcn_modulation_init=0.5" in out and "model.drop_path_rate=0.1" in out
    assert "model.init='flax'" in out
    for field in model_config():
        assert any(line.startswith(f"model.{field}=") for line in out), field


def test_packaged_config_by_name_and_unknown_name(capsys):
    assert train_cmd.main(["--config", "nyu", "--print_config"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "data.max_depth=10.0" in out and "model.max_depth=10.0" in out
    assert train_cmd.main(["--config", "no_such_config", "--print_config"]) == 2
    assert "laser_tof" in capsys.readouterr().err  # the message lists the shipped configs


def test_loader_clips_at_data_max_depth(tiny_dataset):
    from tofjax.data.pipeline import make_loader

    def first(max_depth):
        it = iter(make_loader(tiny_dataset, "test", batch_size=1, num_points=16, num_epochs=1,
                              image_size=(48, 64), max_depth=max_depth))
        return next(it)

    far, near = first(40.0), first(5.0)
    assert far["gt"].max() > 5.0  # the synthetic scenes reach beyond 5 m
    assert near["gt"].max() <= 5.0 and near["sparse_depth"].max() <= 5.0
    keep = far["gt"] <= 5.0
    np.testing.assert_array_equal(near["gt"][keep], far["gt"][keep])


def test_augment_settings_come_from_the_config(tiny_dataset):
    from tofjax.data.pipeline import make_loader

    with pytest.raises(errors.DataError, match="data.augment: unknown field"):
        make_loader(tiny_dataset, "train", batch_size=1, num_points=16, image_size=(48, 64), train=True,
                    augment={"flip_probability": 1.0})
    # No augmentation at all: a training sample's depth maps are those of the evaluation sample
    # of the same record (the colour goes through an HSV round trip even with zero jitter).
    off = {"flip_p": 0.0, "rotation_deg": 0.0, "brightness": 0.0, "contrast": 0.0, "saturation": 0.0,
           "hue": 0.0, "depth_noise_p": 0.0, "hole_p": 0.0}
    kw = dict(batch_size=1, num_points=16, image_size=(48, 64), num_epochs=1)
    train = next(iter(make_loader(tiny_dataset, "test", train=True, augment=off, drop_remainder=False, **kw)))
    plain = [b for b in make_loader(tiny_dataset, "test", **kw)]
    match = [np.array_equal(train["sparse_depth"], b["sparse_depth"]) and np.array_equal(train["gt"], b["gt"])
             for b in plain]
    assert any(match)


def test_inference_restores_only_the_model_variables(tmp_path):
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from tofjax import checkpointing

    manager = checkpointing.make_manager(str(tmp_path))
    state = {"step": jnp.int32(7), "params": {"w": jnp.arange(3.0)}, "batch_stats": {"m": jnp.ones(2)},
             "opt_state": {"mu": jnp.zeros(3), "nu": jnp.zeros(3)}}
    manager.save(7, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                            config=ocp.args.JsonSave({"name": "t"})))
    manager.wait_until_finished()
    manager.close()
    target = {"params": {"w": jax.ShapeDtypeStruct((3,), jnp.float32)},
              "batch_stats": {"m": jax.ShapeDtypeStruct((2,), jnp.float32)}}
    got = checkpointing.restore_variables(str(tmp_path), 7, target)
    assert sorted(got) == ["batch_stats", "params"]
    np.testing.assert_array_equal(got["params"]["w"], [0.0, 1.0, 2.0])
    with pytest.raises(errors.UnreadableCheckpointError) as info:
        checkpointing.restore_variables(str(tmp_path), 7, {"params": {"w": jax.ShapeDtypeStruct((5,), jnp.float32)}})
    assert info.value.__cause__ is not None  # the cause is kept, not dropped
