"""Max reductions whose gradient is computed from an index, never from a float comparison.

`jnp.max`'s JVP finds the maximum's position by comparing the operand with the result for
equality (`x == max(x)`), and under `jit` XLA:CPU may recompute the operand for that comparison
in another fusion than the one that fed the reduction. The two copies are not always bitwise
equal: its fusion emitter contracts `a - b * c` into a fused multiply-add in one loop and not in
the other, so `x == max(x)` can be false everywhere (the maximum then gets no gradient, or a
0/0 = NaN when the position count and the select disagree). That is what made jitted float32
gradients of every CBAM block (max pools of a train-mode BatchNorm output) up to 50 % wrong.

Here the reduction returns the winning position as an integer in the same pass as the value
(a variadic reduce), and the backward pass routes the cotangent with an integer comparison
`iota == argmax`: exact whatever the float rounding of any recomputation. As in torch's
`max(dim)` / `AdaptiveMaxPool2d`, the whole gradient goes to one position (the first maximum)
when several tie.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def _normalise_axes(axis: int | Sequence[int], ndim: int) -> tuple[int, ...]:
    axes = (axis,) if isinstance(axis, int) else tuple(axis)
    return tuple(sorted(a % ndim for a in axes))


def _flat_positions(shape: tuple[int, ...], axes: tuple[int, ...]) -> jax.Array:
    """int32 array broadcastable to `shape`: the row-major position within the reduced axes."""
    reduced = [shape[a] for a in axes]
    strides = np.cumprod([1] + reduced[::-1])[:-1][::-1]
    pos = jnp.zeros([shape[a] if a in axes else 1 for a in range(len(shape))], jnp.int32)
    for a, stride in zip(axes, strides):
        pos = pos + lax.broadcasted_iota(jnp.int32, pos.shape, a) * int(stride)
    return pos


def _max_and_position(x: jax.Array, axes: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """One pass over x: (max over axes, int32 flat position of the first maximum)."""
    pos = jnp.broadcast_to(_flat_positions(x.shape, axes), x.shape)

    def pick(a, b):
        (va, ia), (vb, ib) = a, b
        take_b = (vb > va) | ((vb == va) & (ib < ia)) | jnp.isnan(vb)
        return lax.select(take_b, vb, va), lax.select(take_b, ib, ia)

    init = (jnp.array(-jnp.inf, x.dtype), jnp.array(np.iinfo(np.int32).max, jnp.int32))
    return lax.reduce((x, pos), init, pick, axes)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _max_with_index_grad(x: jax.Array, axes: tuple[int, ...]) -> jax.Array:
    # Not differentiated (inference): the plain reduction, which XLA vectorises; the variadic
    # value-and-position reduce below is only paid for when a gradient is taken.
    return jnp.max(x, axis=axes)


def _max_fwd(x, axes):
    value, position = _max_and_position(x, axes)
    return value, (position, x.shape)


def _max_bwd(axes, residual, g):
    position, shape = residual
    # Integers compared, not floats: the recomputed operand's rounding cannot move the hit.
    hit = _flat_positions(shape, axes) == lax.expand_dims(position, axes)
    return (jnp.where(hit, lax.expand_dims(g, axes), jnp.zeros((), g.dtype)),)


_max_with_index_grad.defvjp(_max_fwd, _max_bwd)


def max_reduce(x: jax.Array, axis: int | Sequence[int], keepdims: bool = False) -> jax.Array:
    """max of `x` over `axis` with an index-routed gradient (see the module docstring).

    Args:
      x: float array of any shape.
      axis: an axis or a sequence of axes to reduce.
      keepdims: keep the reduced axes with size 1, as `jnp.max`.
    Returns:
      the maximum, shaped like `jnp.max(x, axis, keepdims=keepdims)`.
    """
    axes = _normalise_axes(axis, x.ndim)
    out = _max_with_index_grad(x, axes)
    return lax.expand_dims(out, axes) if keepdims else out
