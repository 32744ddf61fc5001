"""One SAND branch as a Flax Linen module, layer for layer as the published network.

The architecture is the one of Spencer, Bowden and Hadfield, *Scale-Adaptive Neural Dense
Features*, CVPR 2019 (section 3.1, figure 2): PSMNet's feature extractor, as the authors
released it. For an ``H x W`` image padded with a 50-px zero border (cropped again at the end):

- ``firstconv_0..2``: three 3x3 conv-BN-ReLU with 32 channels, the first with stride 2
  (1/2 scale); the output is also the decoder's skip connection;
- residual stages of basic blocks (3x3 conv-BN-ReLU, 3x3 conv-BN, plus the shortcut, no ReLU
  after the sum; a 1x1 conv-BN projection where the shape changes): ``layer1`` 3 blocks of 32
  channels, ``layer2`` 16 blocks of 64 with stride 2 (1/4 scale), ``layer3`` 3 blocks of 128,
  ``layer4`` 3 blocks of 128 with dilation 2;
- a spatial pyramid: ``branch1..4`` average-pool ``layer4``'s output with windows 64, 32, 16
  and 8, then a 1x1 conv-BN-ReLU to 32 channels, bilinearly upsampled back to 1/4 scale;
- the decoder: ``[layer2, layer4, branch4, branch3, branch2, branch1]`` concatenated (320
  channels), bilinearly upsampled to 1/2 scale, ``lastconv_0`` (3x3 conv-BN-ReLU, 128
  channels), ``lastconv_1`` (1x1 conv to 32 channels), plus the skip connection;
- bilinear upsampling to the padded full size and the ``final`` 1x1 conv to ``n_dims``.

Every module is named after the published checkpoint's key (``sand_jax.checkpoint`` maps the
state dict onto these variables key for key). The details that decide parity with the
published PyTorch weights are kept exactly:

- convolutions use PyTorch arithmetic (explicit symmetric padding of ``dilation * (k - 1) //
  2``, ``bias=False``);
- batch normalisation reproduces ``torch.nn.BatchNorm2d`` in both modes (epsilon 1e-5,
  PyTorch momentum 0.1), including the *unbiased* batch variance in the running-variance update
  (Flax's own BatchNorm uses the biased one, which would make train-mode statistics drift from
  PyTorch's);
- every bilinear resize has ``align_corners=True`` semantics (``jax.image.resize`` uses
  half-pixel centres and does not match);
- average pooling has window = stride and floors the output size.

Two rewrites are exact up to float rounding (both operations are linear): the upsample to 1/2
scale is fused into ``lastconv_0`` (``sand_jax.nn.resample.upsample_conv3x3``), and the final 1x1
conv runs before the last upsample when it shrinks the channels. Where a pooling window is
longer than the 1/4-scale map, the port pools the whole axis (the published network fails).

Inputs are NHWC float32 in [0, 1]; the module does not validate them (that is the job of
:func:`sand_jax.features`). Beyond the paper, a branch may standardise its input
(``standardize_input``, :class:`InputStandardization`): each image's channels to zero mean and
unit variance over the image, then a learned per-channel affine map, before the zero border.
A gain or offset of the whole image then leaves the descriptors unchanged. The published
network has no such layer, and a branch has it exactly when its variables hold
``params['input_norm']``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax.nn.conv import DEFAULT_CONV_IMPL, check_impl, conv2d
from sand_jax.nn.resample import resize_align_corners, resize_axis_align_corners, upsample_conv3x3

# PyTorch's BatchNorm2d defaults, as the published network was trained with.
BN_EPSILON = 1e-5
BN_MOMENTUM = 0.9  # Flax convention: new = momentum * old + (1 - momentum) * batch.

# (name, blocks, channels, first stride, dilation) for the four residual stages.
STAGES: tuple[tuple[str, int, int, int, int], ...] = (
    ("layer1", 3, 32, 1, 1),
    ("layer2", 16, 64, 2, 1),
    ("layer3", 3, 128, 1, 1),
    ("layer4", 3, 128, 1, 2),
)
# Pooling branches as named in the published checkpoint: branch1 has the largest window.
POOL_BRANCHES: tuple[tuple[str, int], ...] = (
    ("branch1", 64),
    ("branch2", 32),
    ("branch3", 16),
    ("branch4", 8),
)
DEFAULT_PADDING = 50
# InputStandardization's initial affine map: the mean over scikit-image's eight training photos
# of each image's per-channel mean and standard deviation (0-1 scale), so that a network
# trained on raw images sees inputs of the same range when standardisation is switched on.
INPUT_MEAN = (0.467, 0.446, 0.444)
INPUT_STD = (0.189, 0.190, 0.197)
# Added to the per-image variance: a flat image stays flat instead of dividing noise by ~0.
INPUT_EPSILON = 1e-5


class InputStandardization(nn.Module):
    """``(B, H, W, 3)`` -> ``(x - mean) / sqrt(var + INPUT_EPSILON) * scale + bias``, with ``mean``
    and ``var`` of each image and channel over its ``H x W`` pixels (instance normalisation of
    the input) and ``scale``, ``bias`` learned ``(3,)`` parameters (initially
    :data:`INPUT_STD`, :data:`INPUT_MEAN`). float32 whatever the input dtype."""

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        scale = self.param("scale", lambda _: jnp.asarray(INPUT_STD, jnp.float32))
        bias = self.param("bias", lambda _: jnp.asarray(INPUT_MEAN, jnp.float32))
        x = images.astype(jnp.float32)
        mean = jnp.mean(x, axis=(1, 2), keepdims=True)
        var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
        return (x - mean) * jax.lax.rsqrt(var + INPUT_EPSILON) * scale + bias


class BatchNorm(nn.Module):
    """``torch.nn.BatchNorm2d`` over the last axis, in Flax variable layout.

    Variables: ``params/{scale, bias}`` and ``batch_stats/{mean, var}``.
    """

    momentum: float = BN_MOMENTUM
    epsilon: float = BN_EPSILON

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        features = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((features,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((features,), jnp.float32))
        # Statistics and normalisation in float32 whatever the compute dtype (a no-op cast in
        # float32); the output is float32 too: with bfloat16 compute only the operands of the
        # next convolution are rounded (sand_jax.nn.precision).
        x32 = x.astype(jnp.float32)
        if train:
            axes = tuple(range(x.ndim - 1))
            mean = jnp.mean(x32, axis=axes)
            var = jnp.mean(jnp.square(x32 - mean), axis=axes)
            if not self.is_initializing():
                count = np.prod([x.shape[a] for a in axes])
                unbiased = var * (count / max(count - 1, 1))
                ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
                ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * unbiased
        else:
            mean, var = ra_mean.value, ra_var.value
        inv = scale * jax.lax.rsqrt(var + self.epsilon)
        return x32 * inv + (bias - mean * inv)


class Conv(nn.Module):
    """A bias-free square convolution with PyTorch's padding (``dilation * (k - 1) // 2``).

    Same variables as ``nn.Conv(use_bias=False)``: ``params/kernel`` of shape HWIO. The
    convolution is :func:`sand_jax.nn.conv.conv2d` (``lax.conv_general_dilated`` forward) with
    the implementation ``conv_impl`` (:data:`sand_jax.nn.conv.CONV_IMPLS`): ``'onednn'`` (the
    default: float32 through oneDNN on CPUs), ``'custom'`` (reformulated for XLA:CPU) or ``'xla'``
    (XLA's own). The choice changes no variable; forward values agree to float rounding.

    ``dtype``: the compute dtype (``None``: that of the input and the float32 kernel, i.e.
    float32). With ``bfloat16`` the input and the kernel are cast to it; the kernel variable
    stays float32 and its gradient is accumulated and returned in float32.
    """

    features: int
    kernel: int
    stride: int = 1
    dilation: int = 1
    # (H, W): first resize the input to (H, W) (align corners), fused exactly into a 3x3,
    # stride-1 convolution by sand_jax.nn.resample.upsample_conv3x3.
    upsample_to: tuple[int, int] | None = None
    conv_impl: str = DEFAULT_CONV_IMPL
    dtype: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel
        w = self.param(
            "kernel",
            nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
            (k, k, x.shape[-1], self.features),
            jnp.float32,
        )
        if self.dtype is None or jnp.dtype(self.dtype) == jnp.float32:
            dtype = jnp.result_type(x.dtype, w.dtype)
            x, w = x.astype(dtype), w.astype(dtype)
        else:
            x = x.astype(self.dtype)  # w stays float32: conv2d casts it (float32 weight grad)
        if self.upsample_to is not None:
            # Mixed (x bfloat16, w float32): the per-tap product in x's dtype, float32 result.
            mixed = x.dtype if x.dtype != w.dtype else None
            return upsample_conv3x3(x, w, self.upsample_to, operand_dtype=mixed)
        return conv2d(x, w, self.stride, self.dilation, impl=self.conv_impl)


def _conv(
    features: int,
    kernel: int,
    stride: int = 1,
    dilation: int = 1,
    upsample_to: tuple[int, int] | None = None,
    conv_impl: str = DEFAULT_CONV_IMPL,
    name: str | None = None,
    dtype: str | None = None,
):
    """A bias-free convolution with PyTorch's padding: ``dilation`` for 3x3 kernels, 0 for 1x1."""
    if upsample_to is not None and (kernel, stride, dilation) != (3, 1, 1):
        raise ValueError("upsample_to is only fused into 3x3, stride-1, undilated convolutions")
    return Conv(features, kernel, stride, dilation, upsample_to, check_impl(conv_impl), dtype, name=name)


class ConvBN(nn.Module):
    """Convolution, BatchNorm and optionally ReLU (PSMNet's ``convbn``)."""

    features: int
    kernel: int = 3
    stride: int = 1
    dilation: int = 1
    relu: bool = True
    bn_momentum: float = BN_MOMENTUM
    upsample_to: tuple[int, int] | None = None  # resize the input first (see Conv)
    conv_impl: str = DEFAULT_CONV_IMPL  # the convolution's weight gradient (see Conv)
    dtype: str | None = None  # the compute dtype (see Conv)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, upsample_to: tuple[int, int] | None = None) -> jax.Array:
        """``upsample_to``: as the attribute, for a size known only at call time (it wins)."""
        upsample_to = self.upsample_to if upsample_to is None else upsample_to
        x = _conv(
            self.features, self.kernel, self.stride, self.dilation, upsample_to,
            self.conv_impl, name="conv", dtype=self.dtype,
        )(x)
        x = BatchNorm(momentum=self.bn_momentum, name="bn")(x, train)
        return nn.relu(x) if self.relu else x


class ResidualBlock(nn.Module):
    """conv-BN-ReLU, conv-BN, plus the (optionally projected) shortcut; no ReLU after the sum."""

    features: int
    stride: int = 1
    dilation: int = 1
    project: bool = False
    bn_momentum: float = BN_MOMENTUM
    conv_impl: str = DEFAULT_CONV_IMPL
    dtype: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        kw = dict(bn_momentum=self.bn_momentum, conv_impl=self.conv_impl, dtype=self.dtype)
        y = ConvBN(self.features, 3, self.stride, self.dilation, name="conv1", **kw)(x, train)
        y = ConvBN(self.features, 3, 1, self.dilation, relu=False, name="conv2", **kw)(y, train)
        if self.project:
            x = ConvBN(self.features, 1, self.stride, relu=False, name="downsample", **kw)(x, train)
        return y + x


def avg_pool_floor(x: jax.Array, window: int) -> jax.Array:
    """Average pooling with window = stride = ``window``, no padding, floored output size.

    Where the window exceeds an axis (a 1/4-scale map under ``window`` pixels, i.e. inputs
    under about 153 px on a side for the 64 window), that axis is pooled as a whole into one
    cell instead of failing as the published network does. Sizes at least one window long are
    exactly PyTorch's ``AvgPool2d(window, window)``.
    """
    b, h, w, c = x.shape
    kh, kw = min(window, h), min(window, w)
    oh, ow = h // kh, w // kw
    x = x[:, : oh * kh, : ow * kw]
    return x.reshape(b, oh, kh, ow, kw, c).mean(axis=(2, 4))


class WholeMap:
    """The decoder's resizes on the whole map (:meth:`SandBranch.decode`), as the network runs them.

    :meth:`SandBranch.decode` reads every resize from such an object, so that the decoder's
    wiring is written once: :mod:`sand_jax.tiling` passes one that computes the same
    align-corners samples for one output tile only. The three methods:

    - ``pooled(y, branch, deep)``: pyramid branch ``branch``'s (index into
      :data:`POOL_BRANCHES`) pooled map ``y`` resized to ``deep``'s 1/4-scale grid;
    - ``upsample_conv(conv, x, skip, train)``: ``conv`` (``lastconv_0``, a 3x3
      :class:`ConvBN`) of ``x`` resized to ``skip``'s 1/2-scale grid; here fused
      (``upsample_to``: the 320-channel upsampled map is never formed);
    - ``output(x)``: the 1/2-scale map resized to the padded full size, keeping only the
      un-padded window.
    """

    def __init__(self, hw: tuple[int, int], padding: int):
        self.hw, self.padding = (int(hw[0]), int(hw[1])), int(padding)

    def pooled(self, y: jax.Array, branch: int, deep: jax.Array) -> jax.Array:
        return resize_align_corners(y, deep.shape[1:3])

    def upsample_conv(self, conv: ConvBN, x: jax.Array, skip: jax.Array, train: bool) -> jax.Array:
        return conv(x, train, upsample_to=skip.shape[1:3])

    def output(self, x: jax.Array) -> jax.Array:
        (h, w), p = self.hw, self.padding
        x = resize_axis_align_corners(x, 1, h + 2 * p, p, p + h)
        return resize_axis_align_corners(x, 2, w + 2 * p, p, p + w)


class SandBranch(nn.Module):
    """One branch of the siamese SAND network: NHWC image in [0, 1] -> dense descriptors.

    Attributes:
      n_dims: descriptor channels of the output.
      padding: zero border added before and cropped after the network (50 for the published
        weights, whose receptive field was trained with it).
      bn_momentum: running-statistics momentum of every BatchNorm in training mode (Flax
        convention; 0.9 is PyTorch's default 0.1).
      conv_impl: the implementation of every convolution and its gradients, one of
        :data:`sand_jax.nn.conv.CONV_IMPLS` (:mod:`sand_jax.nn.conv`); no variable depends on it,
        and the outputs agree to float rounding.
      dtype: the compute dtype, ``'float32'`` (the default, the published arithmetic) or
        ``'bfloat16'`` (mixed precision: what stays float32 is listed in
        :mod:`sand_jax.nn.precision`). The variables are float32 either way, and so is the output.
      standardize_input: standardise each image first (:class:`InputStandardization`, its
        parameters ``params['input_norm']``); False is the published network.

    ``__call__`` is the network. Its stages are methods too, for callers that run them apart
    (:mod:`sand_jax.tiling`, through ``module.apply(variables, ..., method=...)``):
    :meth:`standardize`, :meth:`stem`, :meth:`residual_stage`, :meth:`pyramid` and :meth:`decode`.
    """

    n_dims: int = 32
    padding: int = DEFAULT_PADDING
    bn_momentum: float = BN_MOMENTUM
    conv_impl: str = DEFAULT_CONV_IMPL
    dtype: str = "float32"
    standardize_input: bool = False

    def setup(self):
        # Submodules are named by their attributes: the published checkpoint's keys.
        mixed = jnp.dtype(self.dtype) != jnp.float32
        cdt = self.dtype if mixed else None
        kw = dict(bn_momentum=self.bn_momentum, conv_impl=self.conv_impl, dtype=cdt)
        self.firstconv_0 = ConvBN(32, 3, stride=2, **kw)
        self.firstconv_1 = ConvBN(32, 3, **kw)
        self.firstconv_2 = ConvBN(32, 3, **kw)
        in_channels = 32
        for stage, blocks, channels, stride, dilation in STAGES:
            for b in range(blocks):
                first = b == 0
                setattr(self, f"{stage}_{b}", ResidualBlock(
                    channels,
                    stride=stride if first else 1,
                    dilation=dilation,
                    project=first and (stride != 1 or in_channels != channels),
                    **kw,
                ))
                in_channels = channels
        for name, _ in POOL_BRANCHES:
            setattr(self, name, ConvBN(32, 1, **kw))
        # Its input is resized to the skip connection's size, known at call time (WholeMap).
        self.lastconv_0 = ConvBN(128, 3, **kw)
        self.lastconv_1 = _conv(32, 1, conv_impl=self.conv_impl, dtype=cdt)
        self.final = _conv(self.n_dims, 1, conv_impl=self.conv_impl, dtype=cdt)
        if self.standardize_input:
            self.input_norm = InputStandardization()

    def __call__(self, images: jax.Array, train: bool = False) -> jax.Array:
        """``images (B, H, W, 3)`` -> ``(B, H, W, n_dims)`` float32."""
        p = self.padding
        _, h, w, _ = images.shape
        x = jnp.pad(self.standardize(images), ((0, 0), (p, p), (p, p), (0, 0)))
        if jnp.dtype(self.dtype) != jnp.float32:
            x = x.astype(self.dtype)
        skip = self.stem(x, train)
        x = skip
        for layer, (stage, *_) in enumerate(STAGES):
            x = self.residual_stage(x, layer, train)
            if stage == "layer2":
                raw = x
        pooled = self.pyramid(x, train)
        x = self.decode(raw, x, pooled, skip, WholeMap((h, w), p), train)
        return x.astype(jnp.float32)

    def standardize(self, images: jax.Array) -> jax.Array:
        """The unpadded images ``(B, H, W, 3)`` as the stem sees them: standardised
        (:class:`InputStandardization`) when ``standardize_input``, else unchanged."""
        return self.input_norm(images) if self.standardize_input else images

    def stem(self, x: jax.Array, train: bool = False) -> jax.Array:
        """``firstconv_0..2``: the padded image ``(B, Hp, Wp, 3)`` -> the 1/2-scale skip
        connection ``(B, ceil(Hp / 2), ceil(Wp / 2), 32)``."""
        x = self.firstconv_0(x, train)
        x = self.firstconv_1(x, train)
        return self.firstconv_2(x, train)

    def residual_stage(self, x: jax.Array, layer: int, train: bool = False) -> jax.Array:
        """The blocks of residual stage ``STAGES[layer]`` (``layer1`` .. ``layer4``)."""
        stage, blocks, *_ = STAGES[layer]
        for b in range(blocks):
            x = getattr(self, f"{stage}_{b}")(x, train)
        return x

    def pyramid(self, deep: jax.Array, train: bool = False) -> tuple[jax.Array, ...]:
        """``layer4``'s map ``(B, h4, w4, 128)`` -> the pooled, 1x1 conv-BN-ReLU maps of
        :data:`POOL_BRANCHES`, in that order (each ``(B, h4 // window, w4 // window, 32)``,
        whole axes where the window is longer), not yet resized."""
        return tuple(getattr(self, name)(avg_pool_floor(deep, window), train)
                     for name, window in POOL_BRANCHES)

    def decode(
        self,
        raw: jax.Array,
        deep: jax.Array,
        pooled: tuple[jax.Array, ...],
        skip: jax.Array,
        resize: WholeMap,
        train: bool = False,
    ) -> jax.Array:
        """The decoder: ``layer2``'s and ``layer4``'s maps ``raw``, ``deep`` (1/4 scale),
        :meth:`pyramid`'s ``pooled`` and the skip connection (1/2 scale) -> ``(B, H, W,
        n_dims)`` descriptors, in the compute dtype. Every resize is ``resize``'s
        (:class:`WholeMap` or one of the same three methods for a window of the map)."""
        resized = {name: resize.pooled(y, k, deep) for k, ((name, _), y) in enumerate(zip(POOL_BRANCHES, pooled))}
        x = jnp.concatenate(
            [raw, deep, resized["branch4"], resized["branch3"], resized["branch2"], resized["branch1"]],
            axis=-1,
        )
        # WholeMap runs the upsample to 1/2 scale and the 3x3 conv fused (sand_jax.nn.resample):
        # the 320-channel upsampled map, the largest activation of the network, is never formed.
        x = resize.upsample_conv(self.lastconv_0, x, skip, train)
        x = self.lastconv_1(x)
        x = x + skip

        # The final 1x1 conv is per-pixel and linear, and so is the bilinear upsample: they
        # commute exactly, so apply the conv first when it shrinks the channels. The upsample
        # then produces only the un-padded window, not the border that is cropped anyway.
        conv_first = self.n_dims < x.shape[-1]
        if conv_first:
            x = self.final(x)
        x = resize.output(x)
        if not conv_first:
            x = self.final(x)
        return x
