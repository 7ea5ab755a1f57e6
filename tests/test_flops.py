"""MAC counting from the jaxpr and per layer (the paper's convention), against hand counts."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from tofjax.models.flops import count_macs, paper_convention_counts
from tofjax.models.layers import ChannelAttention, ConvTranspose3x3s2, DepthwiseConv3x3, batch_norm
from tofjax.ops.image import conv_transpose_3x3_s2


def test_conv_dense_and_transposed_conv_counts():
    x = jnp.ones((2, 8, 10, 3))
    k = jnp.ones((3, 3, 3, 5))
    w = jnp.ones((5, 7))

    def fn(x, k, w):
        y = jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return jnp.einsum("bhwc,cd->bhwd", y, w)

    got = count_macs(fn, x, k, w)
    conv = 2 * 8 * 10 * 5 * 3 * 9           # outputs x (Cin x 3 x 3)
    dot = 2 * 8 * 10 * 7 * 5                 # outputs x contraction
    assert got["conv"] == conv and got["dot"] == dot and got["macs"] == conv + dot
    assert got["macs_torch_convention"] == conv + dot

    t = count_macs(conv_transpose_3x3_s2, jnp.ones((1, 4, 6, 3)), jnp.ones((3, 3, 3, 2)))
    assert t["macs"] == 4 * 6 * 3 * 2 * 9                       # every input pixel meets the kernel once
    assert t["macs_torch_convention"] == 4 * t["macs"]          # counted per output pixel (2H x 2W)


def test_counts_inside_nested_jit():
    a = jnp.ones((4, 6))
    b = jnp.ones((6, 3))
    inner = jax.jit(lambda a, b: a @ b)
    assert count_macs(lambda a, b: inner(a, b) + 1, a, b)["dot"] == 4 * 3 * 6
    np.testing.assert_equal(count_macs(lambda a: a * 2, a)["macs"], 0)


class _Layers(nn.Module):
    """One layer of each kind paper_convention_counts has a rule for, plus one it ignores."""

    @nn.compact
    def __call__(self, x):
        y = nn.Conv(5, (3, 3))(x)                                   # (2, 8, 10, 5)
        y = batch_norm(False, "bn")(y)                              # the model's own BatchNorm
        y = DepthwiseConv3x3()(y)
        y = ChannelAttention(ratio=5)(y) * y                        # fc: 1x1 5->1->5 on (2,1,1,5), twice
        y = ConvTranspose3x3s2(4)(y)                                # (2, 16, 20, 4)
        y = nn.LayerNorm()(y)                                       # no rule: 0
        return nn.Dense(7)(y)                                       # (2, 16, 20, 7)


def test_paper_convention_counts_layer_by_layer():
    x = jnp.ones((2, 8, 10, 3))
    model = _Layers()
    variables = jax.eval_shape(lambda: model.init(jax.random.key(0), x))
    got = paper_convention_counts(model.apply, variables, x)
    conv = 2 * 8 * 10 * 5 * 3 * 9
    depthwise = 2 * 8 * 10 * 5 * 9
    channel_fc = 2 * (2 * 1 * 5 + 2 * 5 * 1)                        # avg and max branch
    transposed = 2 * 16 * 20 * 4 * 5 * 9                            # per output pixel
    dense = 2 * 16 * 20 * 7 * 4
    assert got["conv_linear"] == conv + depthwise + channel_fc + transposed + dense
    bn = 4 * 2 * 8 * 10 * 5
    avg_pool = 2 * 5 * (8 * 10 + 1)
    assert got["norm_pool"] == bn + avg_pool
    assert got["gflops"] == 2 * (got["conv_linear"] + got["norm_pool"]) / 1e9
    assert paper_convention_counts(model.apply, variables, x) == got  # not lost to a cached trace


def test_rows_without_the_3d_branch_match_the_paper_to_the_hundredth():
    """The paper's table (PAPER_TABLES.md) at 640x480: A 417.73 and E 440.52 GFLOPs, BatchNorm
    and average-pool terms included (2.14 G of them: dropping the BN rule shows here)."""
    from tofjax.models.flops import model_cost
    from tofjax.models.toformer import ABLATION_ROWS, model_config

    for row, paper in (("A", 417.73), ("E", 440.52)):
        cfg = model_config()
        cfg.update(ABLATION_ROWS[row])
        assert abs(model_cost(cfg, 480, 640, 2000)["gflops_paper_convention"] - paper) < 0.01, row
