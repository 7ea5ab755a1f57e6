"""Where every variable of ToFormer starts: the torch reference's initialisation as flax
initialisers, in one place (`model_config().init`).

"reference" (the default) draws each tensor as the reference's `ToFormer()` does, in its order
of precedence:
  1. module defaults (torch `reset_parameters`): Conv2d, ConvTranspose2d and Linear weights
     `kaiming_uniform_(a=sqrt(5))`, i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)), and their biases
     U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with the weight's fan_in; BatchNorm and LayerNorm
     weight 1, bias 0. The decoder and DySPN keep these.
  2. `DepthEncoder.__init__` ends with `self.apply(self._init_weights)`: over the whole encoder
     (3D branch included) every Conv2d and Linear *weight* is re-drawn `kaiming_normal_(mode=
     "fan_out", nonlinearity="relu")`, N(0, 2 / fan_out); biases stay as step 1 (or the module)
     left them; norms 1 / 0.
  3. constants the modules set themselves: the layer scales `gamma` and `gamma_xca`
     (`layer_scale_init_value` 1e-6), XCA's `temperature` (ones), DCNv4's biases (its
     `_reset_parameters` zeroes value_proj, output_proj and offset_mask biases; their weights
     are then re-drawn by step 2, so offset_mask is *not* zero), DySPN's `conv_offset_aff` (0).

"flax" is tofjax's scheme before `model.init` existed: flax's defaults (lecun_normal kernels,
zero biases), `gamma_xca` 1, DCNv4's offset_mask kernel 0 with the modulation bias
`model.dcn_modulation_init` (1/9 then). It is not the reference's; it is kept so that every run
trained with it (all trained numbers committed before the field) can be reproduced. A saved
config without `model.init` reads as "flax" (`checkpointing.upgrade_legacy_model_section`).

Every random initialiser here is `batched_init.deferrable`: the same draw, batched with the
others when the model is initialised through `batched_init` (what training does).

Fans follow torch's `_calculate_fan_in_and_fan_out` on torch's weight layout, whatever the
flax layout (`LAYOUTS`): fan_in = in_channels/groups x kh x kw, fan_out = out_channels x kh x kw.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
from flax.linen import initializers as flax_init

from tofjax.models.batched_init import deferrable

Initializer = Callable[..., jax.Array]

SCHEMES = ("reference", "flax")

# flax kernel layout -> (in_axis, out_axis) giving torch's fans for flax's variance_scaling.
LAYOUTS = {
    "conv": (-2, -1),        # (kh, kw, I, O), torch Conv2d (O, I, kh, kw)
    "dense": (-2, -1),       # (I, O), torch Linear (O, I)
    "depthwise": ((), -1),   # (kh, kw, C), torch (C, 1, kh, kw): fan_in kh*kw, fan_out C*kh*kw
    "transposed": (-1, -2),  # (kh, kw, I, O), torch ConvTranspose2d (I, O, kh, kw): fan_in O*kh*kw
}

LAYER_SCALE_INIT = 1e-6  # the reference's layer_scale_init_value (SDC gamma, LGFI gamma, gamma_xca)


def kaiming_normal_fan_out(layout: str) -> Initializer:
    """torch `kaiming_normal_(w, mode="fan_out", nonlinearity="relu")`: N(0, 2 / fan_out)
    (not truncated), the reference encoder's `_init_weights` for Conv2d and Linear weights."""
    in_axis, out_axis = LAYOUTS[layout]
    return deferrable(flax_init.variance_scaling(2.0, "fan_out", "normal", in_axis=in_axis, out_axis=out_axis))


def torch_default_kernel(layout: str) -> Initializer:
    """torch `kaiming_uniform_(w, a=sqrt(5))` of Conv2d / ConvTranspose2d / Linear
    `reset_parameters`: gain^2 = 2 / (1 + 5), so U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    in_axis, out_axis = LAYOUTS[layout]
    return deferrable(flax_init.variance_scaling(1.0 / 3.0, "fan_in", "uniform", in_axis=in_axis, out_axis=out_axis))


def torch_default_bias(fan_in: int) -> Initializer:
    """torch's bias default in `reset_parameters`: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in
    that of the layer's weight (a bias alone does not know it)."""
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return deferrable(init)


def lecun_normal(layout: str) -> Initializer:
    """flax's default kernel init as the "flax" scheme used it: lecun_normal with flax's own
    fans (depthwise kernels: `in_axis=(0, 1), out_axis=()`, as that scheme drew them)."""
    if layout == "depthwise":
        return deferrable(flax_init.lecun_normal(in_axis=(0, 1), out_axis=()))
    return deferrable(flax_init.lecun_normal())


def dcn_offset_mask_bias(groups: int, modulation: float) -> Initializer:
    """DCNv4 offset_mask bias: offsets 0 and every modulation scalar `modulation` (channels
    g*27+18 .. g*27+26 of each group g). The reference's DCNv4 zeroes it: modulation 0."""
    def init(key, shape, dtype=jnp.float32):
        del key
        channel = jnp.arange(shape[0])
        is_mod = (channel % 27 >= 18) & (channel < groups * 27)
        return jnp.where(is_mod, modulation, 0.0).astype(dtype)

    return init


@dataclasses.dataclass(frozen=True)
class Inits:
    """How one part of the network (the encoder, or the decoder with DySPN) draws its weights.

    `kernel(layout)` and `bias(fan_in)` serve every Conv2d, ConvTranspose2d and Linear of that
    part; the constants are those of step 3 in the module docstring.
    """
    scheme: str = "reference"
    part: str = "encoder"  # "encoder" (DepthEncoder, _init_weights applies) | "decoder"
    dcn_modulation: float = 0.0

    def __post_init__(self):
        if self.scheme not in SCHEMES:
            raise ValueError(f"model.init={self.scheme!r}: use one of {', '.join(map(repr, SCHEMES))}")
        if self.part not in ("encoder", "decoder"):
            raise ValueError(f"Inits.part={self.part!r}: 'encoder' or 'decoder'")

    def kernel(self, layout: str) -> Initializer:
        if self.scheme == "flax":
            return lecun_normal(layout)
        return kaiming_normal_fan_out(layout) if self.part == "encoder" else torch_default_kernel(layout)

    def bias(self, fan_in: int) -> Initializer:
        return flax_init.zeros if self.scheme == "flax" else torch_default_bias(fan_in)

    @property
    def xca_layer_scale(self) -> float:
        """gamma_xca: the reference's 1e-6 (XCA off at step 0); the "flax" scheme's 1."""
        return 1.0 if self.scheme == "flax" else LAYER_SCALE_INIT

    def dcn_offset_mask_kernel(self) -> Initializer:
        """Reference: DCNv4 zeroes it, `_init_weights` re-draws it like every Linear weight."""
        return flax_init.zeros if self.scheme == "flax" else self.kernel("dense")

    def dcn_bias(self) -> Initializer:
        """DCNv4's value_proj / output_proj biases: zero in both schemes (DCNv4's own reset)."""
        return flax_init.zeros


def inits_for(cfg, part: str) -> Inits:
    """The Inits of `part` ("encoder" | "decoder") for a model config (`model.init`,
    `model.dcn_modulation_init`; configs without them read as the reference's)."""
    return Inits(scheme=cfg.get("init", "reference"), part=part,
                 dcn_modulation=float(cfg.get("dcn_modulation_init", 0.0)))
