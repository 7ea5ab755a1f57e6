"""The full network: size, ablation switches, jit at two resolutions, padding invariance,
finite gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tofjax.models.flops import paper_convention_counts
from tofjax.models.toformer import (ABLATION_ROWS, PAPER_GFLOPS_480x640, PAPER_PARAMETERS, ToFormer,
                                    ablation_row_of, example_batch, model_config)


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def _shapes(cfg, batch):
    return jax.eval_shape(lambda: ToFormer(cfg).init(jax.random.key(0), batch))


def test_parameter_count_matches_paper():
    shapes = _shapes(model_config(), example_batch(1, 32, 32, 32))
    assert _count(shapes["params"]) == PAPER_PARAMETERS


# Parameters of each row (F: the paper's 7,610,537; the paper gives no other row's count).
ROW_PARAMETERS = {"A": 7_041_549, "B": 7_061_313, "C": 7_590_773, "D": 7_455_201, "E": 7_132_105,
                  "F": PAPER_PARAMETERS, "F_sparse_to_dense": 7_579_081}


def _row_config(row):
    cfg = model_config()
    cfg.update(ABLATION_ROWS[row])
    return cfg


@pytest.mark.parametrize("row", sorted(ABLATION_ROWS))
def test_each_ablation_row_has_exactly_its_parts(row):
    cfg = _row_config(row)
    params = _shapes(cfg, example_batch(1, 32, 32, 32))["params"]
    assert _count(params) == ROW_PARAMETERS[row]
    encoder = params["encoder"]
    assert ("branch3d_stage0" in encoder) == cfg.use_branch3d
    assert ("dyspn" in params) == cfg.use_dyspn
    assert {"gd_dec0.0", "cf_dec0.0"} <= set(params["decoder"])  # the heads stay without DySPN
    stage0 = encoder["stages.0"]
    assert ("3" in stage0) == cfg.use_stage0_lgfi and {"0", "1", "2"} <= set(stage0)
    width = 96 if cfg.use_branch3d else 64
    assert stage0["0"]["pwconv1"]["kernel"].shape == (width, 6 * width)
    if cfg.use_branch3d:
        branch = encoder["branch3d_stage0"]
        assert ("dcn5.0" in branch) == (cfg.branch3d_interaction == "jpp")
        assert branch["conv7.1"]["kernel"].shape == (1, 1, 64, 32)


def test_rows_follow_the_papers_table():
    has = {row: (sw["use_dyspn"], sw["use_stage0_lgfi"], sw["use_branch3d"])
           for row, sw in ABLATION_ROWS.items()}
    assert has["A"] == (False, False, False) and has["B"] == (True, False, False)
    assert has["C"] == (False, True, True) and has["D"] == (True, False, True)
    assert has["E"] == (True, True, False) and has["F"] == has["F_sparse_to_dense"] == (True, True, True)
    assert ABLATION_ROWS["F_sparse_to_dense"]["branch3d_interaction"] == "sparse_to_dense"
    assert ablation_row_of(model_config()) == "F"


def test_ablation_rows_cost_what_the_paper_says_at_480x640():
    """Paper-convention GFLOPs of every row within 1 % of the paper's table (tracing only)."""
    batch = example_batch(1, 480, 640, 2000)
    for row in ABLATION_ROWS:
        model = ToFormer(_row_config(row))
        shapes = _shapes(model.cfg, example_batch(1, 32, 32, 32))
        got = paper_convention_counts(lambda v, b: model.apply(v, b)["pred"], shapes, batch)["gflops"]
        if row in PAPER_GFLOPS_480x640:
            assert got == pytest.approx(PAPER_GFLOPS_480x640[row], rel=0.01), row
        else:  # the 3D-interaction row: F less its two DCNv4 layers (the paper gives no figure)
            assert 495 < got < PAPER_GFLOPS_480x640["F"], row


def test_unknown_switch_values_are_clear_errors():
    cfg = model_config()
    cfg.branch3d_interaction = "pooled"
    with pytest.raises(ValueError, match="branch3d_interaction='pooled'"):
        _shapes(cfg, example_batch(1, 32, 32, 32))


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
