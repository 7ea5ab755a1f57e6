"""The full network: size, ablation switches, jit at two resolutions, padding invariance,
finite gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.models.toformer import ABLATION_ROWS, ToFormer, example_batch, model_config

PAPER_PARAMETERS = 7_610_537


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def _shapes(cfg, batch):
    return jax.eval_shape(lambda: ToFormer(cfg).init(jax.random.key(0), batch))


def test_parameter_count_matches_paper():
    shapes = _shapes(model_config(), example_batch(1, 32, 32, 32))
    assert _count(shapes["params"]) == PAPER_PARAMETERS


@pytest.mark.parametrize("row", sorted(ABLATION_ROWS))
def test_each_ablation_row_builds(row):
    cfg = model_config()
    cfg.update(ABLATION_ROWS[row])
    shapes = _shapes(cfg, example_batch(1, 32, 32, 32))
    n = _count(shapes["params"])
    if row == "F":
        assert n == PAPER_PARAMETERS
    else:
        assert n < PAPER_PARAMETERS  # every other row removes a part
    params = shapes["params"]
    assert ("branch3d_stage0" in params["encoder"]) == cfg.use_branch3d
    assert ("dyspn" in params) == cfg.use_spn
    if cfg.use_branch3d:
        assert ("dcn5.0" in params["encoder"]["branch3d_stage0"]) == cfg.use_jpp


def test_size_not_divisible_by_16_is_a_clear_error():
    with pytest.raises(ValueError, match="not divisible by 16"):
        _shapes(model_config(), example_batch(1, 40, 32, 32))


@pytest.fixture(scope="module")
def model_and_variables():
    cfg = model_config()
    model = ToFormer(cfg)
    variables = jax.jit(model.init)(jax.random.key(0), example_batch(1, 32, 48, 64))
    return model, variables


@pytest.fixture(scope="module")
def forward(model_and_variables):
    model, _ = model_and_variables
    return jax.jit(lambda v, b: model.apply(v, b))


def test_jit_forward_at_two_resolutions(model_and_variables, forward):
    _, variables = model_and_variables
    for h, w in ((32, 48), (48, 32)):
        out = forward(variables, example_batch(2, h, w, 64, seed=1))
        assert out["pred"].shape == (2, h, w, 1)
        assert out["pred_init"].shape == (2, h, w, 1)
        assert out["pred_2"].shape == (2, h // 2, w // 2, 1)
        assert out["pred_4"].shape == (2, h // 4, w // 4, 1)
        assert bool(jnp.all(out["pred"] >= 0)) and bool(jnp.all(jnp.isfinite(out["pred"])))


def test_padding_points_change_nothing(model_and_variables, forward):
    """48 real points alone vs the same 48 plus 16 masked padding rows."""
    _, variables = model_and_variables
    padded = example_batch(1, 32, 48, 64, seed=2, valid_points=48)
    unpadded = dict(padded, points=padded["points"][:, :48], point_mask=padded["point_mask"][:, :48])
    a = forward(variables, padded)["pred"]
    b = forward(variables, unpadded)["pred"]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    # Moving the padding rows (and their garbage pixel) must not matter either.
    shuffled = dict(padded, points=padded["points"].copy())
    shuffled["points"][:, 48:, :2] = 123.0
    np.testing.assert_allclose(np.asarray(forward(variables, shuffled)["pred"]), np.asarray(a), atol=1e-5)


def test_training_mode_gradients_are_finite_and_padding_free(model_and_variables):
    model, variables = model_and_variables
    batch = example_batch(2, 32, 48, 64, seed=3, valid_points=40)

    def loss(params, batch):
        out, updates = model.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                   batch, train=True, mutable=["batch_stats"])
        return jnp.mean(jnp.abs(out["pred"] - batch["gt"])), updates

    grad_fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    (value, updates), grads = grad_fn(variables["params"], batch)
    assert np.isfinite(float(value))
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    # The deformable and attention paths receive gradient (not cut off somewhere).
    enc = grads["encoder"]
    branch = enc["branch3d_stage0"]
    for name in ("dcn5.0", "dcn6.0"):
        assert float(jnp.abs(branch[name]["value_proj"]["kernel"]).sum()) > 0
        assert float(jnp.abs(branch[name]["offset_mask"]["kernel"]).sum()) > 0
    assert float(jnp.abs(branch["conv1"]["0"]["kernel"]).sum()) > 0  # EdgeConv learns
    assert float(jnp.abs(enc["stages.0"]["3"]["xca"]["qkv"]["kernel"]).sum()) > 0
    assert float(jnp.abs(grads["dyspn"]["conv_offset_aff"]["kernel"]).sum()) > 0
    # Batch statistics of the EdgeConv BN ignore the 24 padding points.
    garbage = dict(batch, points=batch["points"].copy())
    garbage["points"][:, 40:] = 50.0
    (value2, updates2), _ = grad_fn(variables["params"], garbage)
    np.testing.assert_allclose(float(value2), float(value), rtol=1e-5)
    bn = lambda u: np.asarray(u["batch_stats"]["encoder"]["branch3d_stage0"]["conv1"]["1"]["mean"])
    np.testing.assert_allclose(bn(updates2), bn(updates), atol=1e-5)
