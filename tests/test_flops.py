"""MAC counting from the jaxpr, against hand counts."""

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.flops import count_macs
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
