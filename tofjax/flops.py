"""Multiply-accumulate counts of a jitted function, read off its jaxpr.

XLA's cost analysis counts 2 FLOPs per multiply-add *and* element-wise work, and profilers of
the torch world (thop, fvcore) count a transposed convolution as a dense convolution over its
output grid (4x its true work at stride 2). Counting the convolutions and matmuls of the jaxpr
directly makes both conventions explicit:

    macs                 true multiply-adds of conv_general_dilated and dot_general
    macs_torch_convention  the same with stride-2 transposed convolutions counted per output pixel
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax.extend import core as jax_core


def _sub_jaxprs(eqn):
    for value in eqn.params.values():
        for item in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(item, jax_core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax_core.Jaxpr):
                yield item


def _count(jaxpr, totals: dict) -> None:
    for eqn in jaxpr.eqns:
        for sub in _sub_jaxprs(eqn):
            _count(sub, totals)
        name = eqn.primitive.name
        if name == "conv_general_dilated":
            out = eqn.outvars[0].aval.shape
            kernel = eqn.invars[1].aval.shape
            spec = eqn.params["dimension_numbers"].rhs_spec   # (out, in, *spatial)
            per_output = kernel[spec[1]] * int(np.prod([kernel[i] for i in spec[2:]]))
            dense = float(np.prod(out)) * per_output
            dilation = float(np.prod(eqn.params["lhs_dilation"]))  # transposed conv: zeros inserted
            totals["conv"] += dense / dilation
            totals["conv_torch"] += dense
        elif name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            totals["dot"] += float(np.prod(eqn.outvars[0].aval.shape)) * float(
                np.prod([lhs[i] for i in contract]))


def count_macs(fn: Callable, *args) -> dict[str, float]:
    """-> {"conv", "dot", "macs", "macs_torch_convention"} multiply-adds of fn(*args)."""
    totals = {"conv": 0.0, "conv_torch": 0.0, "dot": 0.0}
    _count(jax.make_jaxpr(fn)(*args).jaxpr, totals)
    return {"conv": totals["conv"], "dot": totals["dot"], "macs": totals["conv"] + totals["dot"],
            "macs_torch_convention": totals["conv_torch"] + totals["dot"]}
