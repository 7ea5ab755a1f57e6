"""The 3D branch's two interactions: "jpp" (dense-to-dense) and "sparse_to_dense"."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.models.branch3d import Branch3D
from tofjax.models.toformer import example_batch, model_config
from tofjax.ops import points as points_lib
from tofjax.ops import scatter


def _branch(interaction: str):
    cfg = model_config()
    cfg.branch3d_interaction = interaction
    cfg.knn_k = 4
    return Branch3D(cfg)


def test_sparse_to_dense_writes_projected_points_into_their_cells_only():
    batch = example_batch(1, 32, 32, 24, seed=4, valid_points=20)
    enc_0 = jax.random.normal(jax.random.key(0), (1, 32, 32, 64))
    args = (enc_0, jnp.asarray(batch["points"]), jnp.asarray(batch["point_mask"]))
    branch = _branch("sparse_to_dense")
    variables = branch.init(jax.random.key(1), *args)
    assert not any(name.startswith("dcn") for name in variables["params"])
    # Same parameter shapes as "jpp" less the two DCNv4 layers: converted weights fit both.
    jpp = jax.eval_shape(lambda: _branch("jpp").init(jax.random.key(1), *args))["params"]
    assert {k: v for k, v in jpp.items() if not k.startswith("dcn")}.keys() == variables["params"].keys()

    x3d, _ = branch.apply(variables, *args)
    assert x3d.shape == (1, 16, 16, 32)
    pixels = np.asarray(points_lib.point_pixels(batch["points"]))[0, :20]
    occupied = np.zeros((16, 16), bool)
    occupied[pixels[:, 0] // 2, pixels[:, 1] // 2] = True
    nonzero = np.abs(np.asarray(x3d[0])).sum(-1) > 0
    assert not nonzero[~occupied].any() and nonzero[occupied].all()

    # Projecting each point then summing per cell = projecting the summed (sparse) grid.
    _, state = branch.apply(variables, *args, capture_intermediates=True)
    desc = state["intermediates"]["linear4.1"]["__call__"][0]                 # (1, N, 64)
    grid = scatter.jpp_pool(desc, points_lib.point_pixels(batch["points"]),
                            jnp.asarray(batch["point_mask"]), (16, 16))
    p = variables["params"]
    w = p["conv7.0"]["kernel"][0, 0] @ p["conv7.1"]["kernel"][0, 0]           # (64, 32)
    expected = np.asarray(grid @ w)  # float32 sums in another order: tolerance on the magnitude
    np.testing.assert_allclose(np.asarray(x3d), expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())
