"""Building blocks shared by encoder, 3D branch and decoder (NHWC, torch-mirroring names)."""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from tofjax.models.initializers import Inits
from tofjax.ops import image as image_ops
from tofjax.ops import norm as norm_ops

BN_EPS = 1e-5
LN_EPS = 1e-6

# What the backward pass keeps (model_config().remat): "none" keeps every activation XLA wants;
# "blocks" keeps only the input of each residual block (CBAM BasicBlock, SDC, LGFI, decoder
# ConvBNReLU head, DCNv4, DySPN iteration) and recomputes the block's inside in the backward
# pass, one more forward pass of compute meant to buy memory. On XLA:CPU it buys none (slower
# and larger: experiments/results/train_speed.md); it is there for accelerators.
REMAT_MODES = ("none", "blocks")

# Mixed precision (model_config().compute_dtype): the `dtype` of a module is the dtype its
# convolutions and dense layers compute in; parameters, BatchNorm, LayerNorm, softmaxes, the
# loss and the optimiser stay float32. Layers whose outputs are geometry (depth heads, sampling
# offsets, modulation, confidence) and the kNN distances are float32 whatever the setting.
COMPUTE_DTYPES = ("float32", "bfloat16")


def remat_mode(cfg) -> str:
    """model.remat of a model config ("none" for configs written before the field existed)."""
    return cfg.get("remat", "none")


def compute_dtype(cfg) -> jnp.dtype:
    """model.compute_dtype of a model config as a dtype (float32 for configs that predate it)."""
    return jnp.dtype(cfg.get("compute_dtype", "float32"))


def rematted(module_cls, remat: str, static_argnums: tuple[int, ...] = (2,)):
    """`module_cls`, or `nn.remat` of it when remat == "blocks" (same variables and names).

    static_argnums count `self` as 0: (2,) marks `__call__(self, x, train)`'s `train` static.
    """
    if remat not in REMAT_MODES:
        raise ValueError(f"remat={remat!r}: use one of {', '.join(map(repr, REMAT_MODES))}")
    return nn.remat(module_cls, static_argnums=static_argnums) if remat == "blocks" else module_cls


class BatchNorm(nn.Module):
    """torch BatchNorm2d over the last axis (NHWC): batch statistics in training, running ones
    in eval. Variables mirror flax's nn.BatchNorm (params scale, bias; batch_stats mean, var),
    so converted weights and checkpoints are interchangeable with it.

    Unlike flax, and like torch: the statistics are two-pass, and the running variance takes
    the *unbiased* batch variance (x n / (n - 1)); new = momentum * old + (1 - momentum) * batch.
    torch's `num_batches_tracked` only matters with momentum=None (a cumulative average), which
    the reference never uses, so it is not kept.
    """
    use_running_average: bool
    momentum: float = 0.9
    epsilon: float = BN_EPS

    @nn.compact
    def __call__(self, x, mask=None):
        """x (..., C); mask bool broadcastable to x.shape[:-1] + (1,) (training statistics only)."""
        x = x.astype(jnp.float32)  # statistics in float32 under mixed precision too
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        if self.use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            mean, var, n = norm_ops.batch_moments(x, mask)
            if not self.is_initializing():
                ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
                ra_var.value = (self.momentum * ra_var.value
                                + (1 - self.momentum) * norm_ops.unbiased(var, n))
        # flax's order of operations (parity of the eval forward pass was proven with it).
        return (x - mean) * (jax.lax.rsqrt(var + self.epsilon) * scale) + bias


def batch_norm(train: bool, name: str) -> BatchNorm:
    """BatchNorm2d equivalent: eps 1e-5, torch momentum 0.1 (decay 0.9)."""
    return BatchNorm(use_running_average=not train, name=name)


ENCODER_INITS = Inits(part="encoder")  # module defaults: the reference's (tofjax.models.initializers)
DECODER_INITS = Inits(part="decoder")


def conv(features: int, kernel: int, name: str, stride: int = 1, padding: int | None = None,
         dilation: int = 1, use_bias: bool = True, dtype: Any = jnp.float32,
         inits: Inits = ENCODER_INITS) -> Callable[[jax.Array], jax.Array]:
    """torch Conv2d(k, stride, padding=k//2 by default) in NHWC, computing in `dtype`.

    Returns the layer to call on x (B, H, W, Cin) inside a compact method: the nn.Conv is built
    on that call, because torch's bias init needs the weight's fan_in, Cin x k x k.
    """
    pad = kernel // 2 * dilation if padding is None else padding

    def layer(x):
        return nn.Conv(features, (kernel, kernel), strides=(stride, stride),
                       padding=((pad, pad), (pad, pad)), kernel_dilation=(dilation, dilation),
                       use_bias=use_bias, dtype=dtype, kernel_init=inits.kernel("conv"),
                       bias_init=inits.bias(x.shape[-1] * kernel * kernel), name=name)(x)

    return layer


def dense(features: int, name: str, use_bias: bool = True, dtype: Any = jnp.float32,
          inits: Inits = ENCODER_INITS) -> Callable[[jax.Array], jax.Array]:
    """torch Linear(Cin -> features) on the last axis; built when called (bias fan_in = Cin)."""

    def layer(x):
        return nn.Dense(features, use_bias=use_bias, dtype=dtype, kernel_init=inits.kernel("dense"),
                        bias_init=inits.bias(x.shape[-1]), name=name)(x)

    return layer


def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, torch's default."""
    return nn.gelu(x, approximate=False)


def h_swish(x: jax.Array) -> jax.Array:
    return x * jax.nn.relu6(x + 3.0) / 6.0


class ConvBNReLU(nn.Module):
    """conv_bn_relu(cin, cout, k, bn): conv (bias only without BN) [BN] ReLU. Keys "0", "1"."""
    features: int
    kernel: int = 3
    bn: bool = True
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x, train: bool = False):
        x = conv(self.features, self.kernel, "0", use_bias=not self.bn, dtype=self.dtype,
                 inits=self.inits)(x)
        if self.bn:
            x = batch_norm(train, "1")(x)
        return nn.relu(x)


class _SharedMLP(nn.Module):
    """1x1 conv (C -> C/ratio), ReLU, 1x1 conv back; keys "0" and "2" as in torch's Sequential."""
    ratio: int
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        x = nn.relu(conv(c // self.ratio, 1, "0", use_bias=False, dtype=self.dtype, inits=self.inits)(x))
        return conv(c, 1, "2", use_bias=False, dtype=self.dtype, inits=self.inits)(x)


class ChannelAttention(nn.Module):
    """CBAM channel attention: sigmoid(fc(avg) + fc(max)) with one shared `fc`."""
    ratio: int
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        fc = _SharedMLP(self.ratio, self.dtype, self.inits, name="fc")
        avg, mx = image_ops.channel_pools(x)
        return jax.nn.sigmoid(fc(avg) + fc(mx))


class SpatialAttention(nn.Module):
    """CBAM spatial attention: sigmoid(conv7x7([mean_c, max_c]))."""
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        return jax.nn.sigmoid(conv(1, 7, "conv1", use_bias=False, inits=self.inits)(
            image_ops.spatial_pools(x)))


class BasicBlock(nn.Module):
    """CBAM BasicBlock: conv BN ReLU conv BN, channel then spatial attention, residual, ReLU.

    The residual is projected (1x1 conv + BN) when the stride or channel count changes.
    """
    features: int
    stride: int = 1
    ratio: int = 16
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x, train: bool = False):
        if self.stride == 2:
            out = Conv3x3Stride2(self.features, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)),
                                 use_bias=False, dtype=self.dtype,
                                 kernel_init=self.inits.kernel("conv"), name="conv1")(x)
        else:
            out = conv(self.features, 3, "conv1", stride=self.stride, use_bias=False,
                       dtype=self.dtype, inits=self.inits)(x)
        out = nn.relu(batch_norm(train, "bn1")(out))
        out = conv(self.features, 3, "conv2", use_bias=False, dtype=self.dtype, inits=self.inits)(out)
        out = batch_norm(train, "bn2")(out)
        out = ChannelAttention(self.ratio, self.dtype, self.inits, name="ca")(out) * out
        out = SpatialAttention(self.inits, name="sa")(out) * out
        if self.stride != 1 or x.shape[-1] != self.features:
            x = Downsample(self.features, self.stride, self.dtype, self.inits,
                           name="downsample")(x, train)
        return nn.relu(out + x)


class Downsample(nn.Module):
    """Residual projection of BasicBlock: 1x1 conv (stride) + BN. Keys "0", "1"."""
    features: int
    stride: int
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x, train: bool = False):
        # A 1x1 conv with stride s reads every s-th pixel: subsample first, then a stride-1
        # conv, whose gradients stay on XLA:CPU's fast path (the strided form's do not).
        x = conv(self.features, 1, "0", use_bias=False, dtype=self.dtype, inits=self.inits)(
            x[:, ::self.stride, ::self.stride])
        return batch_norm(train, "1")(x)


class Conv3x3Stride2(nn.Conv):
    """nn.Conv(features, (3, 3), strides=2, padding=1, use_bias=False) computed by
    `ops.image.conv3x3_stride2` (whose gradients stay on XLA:CPU's fast convolution path).

    An nn.Conv subclass with nn.Conv's own variable ("kernel", (3, 3, Cin, Cout), its init),
    so weights, checkpoints and the per-layer cost counter (`tofjax.models.flops`) see a plain conv.
    """

    @nn.compact
    def __call__(self, x):
        if tuple(self.kernel_size) != (3, 3) or self.use_bias:
            raise ValueError("Conv3x3Stride2: a 3x3 kernel without bias only")
        kernel = self.param("kernel", self.kernel_init, (3, 3, x.shape[-1], self.features),
                            self.param_dtype)
        dtype = self.dtype or jnp.float32
        return image_ops.conv3x3_stride2(x.astype(dtype), kernel.astype(dtype))


class CoordAtt(nn.Module):
    """Coordinate attention (reduction 32): x * a_w * a_h from pooled rows and columns."""
    reduction: int = 32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x, train: bool = False):
        _, h, _, c = x.shape
        mid = max(8, c // self.reduction)
        y = image_ops.coordinate_pools(x)                       # (B, H + W, 1, C)
        y = h_swish(batch_norm(train, "bn1")(conv(mid, 1, "conv1", inits=self.inits)(y)))
        y_h, y_w = y[:, :h], y[:, h:]                          # (B, H, 1, mid), (B, W, 1, mid)
        a_h = jax.nn.sigmoid(conv(c, 1, "conv_h", inits=self.inits)(y_h))        # (B, H, 1, C)
        a_w = jax.nn.sigmoid(conv(c, 1, "conv_w", inits=self.inits)(y_w))        # (B, W, 1, C)
        return x * a_w.transpose(0, 2, 1, 3) * a_h


class DepthwiseConv3x3(nn.Module):
    """Depthwise 3x3 conv (no bias) holding a (3, 3, C) kernel; see `ops.image.depthwise_conv3x3`."""
    dilation: int = 1
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", self.inits.kernel("depthwise"), (3, 3, x.shape[-1]))
        return image_ops.depthwise_conv3x3(x, kernel, self.dilation)


class ConvTransposeBNReLU(nn.Module):
    """ConvTranspose2d(k3, s2, p1, output_padding 1, no bias) BN ReLU: doubles H and W.

    Keys "0" (param `transposed_kernel` (3, 3, Cin, Cout)) and "1" (BN).
    """
    features: int
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x, train: bool = False):
        up = ConvTranspose3x3s2(self.features, self.dtype, self.inits, name="0")(x)
        return nn.relu(batch_norm(train, "1")(up))


class ConvTranspose3x3s2(nn.Module):
    """Holds the (3, 3, Cin, Cout) kernel of `ops.image.conv_transpose_3x3_s2` (no bias)."""
    features: int
    dtype: Any = jnp.float32
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        kernel = self.param("transposed_kernel", self.inits.kernel("transposed"),
                            (3, 3, x.shape[-1], self.features))
        return image_ops.conv_transpose_3x3_s2(x.astype(self.dtype), kernel.astype(self.dtype))


class Conv3x3Head(nn.Module):
    """Reflection pad 1 then a 3x3 conv to one channel with bias (key "conv")."""
    inits: Inits = ENCODER_INITS

    @nn.compact
    def __call__(self, x):
        return conv(1, 3, "conv", padding=0, inits=self.inits)(image_ops.reflection_pad1(x))
