"""The 3-D stacked hourglass of paper section 4 (after PSMNet) and soft-argmin disparity.

The regulariser follows PSMNet's ``stackhourglass`` model (Chang and Chen, CVPR 2018), written
here in Flax Linen (no code copied), with the width as a parameter (PSMNet: 32):

- ``dres0``: two 3x3x3 conv-BN-ReLU from the ``2C``-channel cost volume to ``width``; ``dres1``:
  conv-BN-ReLU, conv-BN, plus its input (residual);
- three :class:`Hourglass` modules, each: a stride-2 conv-BN-ReLU to ``2 width`` (1/8 scale
  for a 1/4-scale volume), conv-BN (``pre``), a stride-2 conv-BN-ReLU (1/16), conv-BN-ReLU, a
  stride-2 transposed conv-BN back to 1/8 (``post``), a transposed conv-BN back to the volume's
  scale. The skips between consecutive hourglasses are PSMNet's: hourglass ``k > 1`` adds the
  previous hourglass's ``post`` to its own ``pre``; hourglasses 2 and 3 add hourglass 1's
  ``pre`` to their ``post`` (hourglass 1 adds its own ``pre``); every hourglass output adds the
  trunk's ``cost0``;
- three classifiers (conv-BN-ReLU, then a 3x3x3 conv to ``out_channels``), one per hourglass
  output: the **intermediate outputs**, accumulated as PSMNet does (``cost2 += cost1``,
  ``cost3 += cost2``).

Where the paper is silent:

- **Skips from the early feature layers** (the paper's "additional skip connections ... before
  the final upsampling and regression"): the published SAND branch exposes only its final
  descriptors (whose decoder already carries a skip from its first, 1/2-scale layers), so the
  skip here is any 2-D map at the volume's resolution (the left SAND features as pooled for
  the volume, in ``train.disparity``), projected by a learned 1x1 layer to ``width`` and added,
  broadcast over disparity, to each hourglass output before its classifier. Without it
  (``skip=None``) the network is PSMNet's.
- **Upsampling and regression** as PSMNet: each output is upsampled trilinearly (align
  corners, as ``F.upsample`` did in PSMNet's PyTorch) to ``(D, H, W)`` and the disparity is
  ``sum_d d * softmax_d(s)`` of the network's score ``s`` (PSMNet's ``softmax(c)``, which the
  network learns as a similarity; :func:`soft_argmin` is the same of ``-cost``).
- Initialisation as PSMNet: conv kernels normal with std ``sqrt(2 / (27 * out_channels))``,
  BN scale 1 and bias 0. Batch norm is :class:`sand_jax.nn.network.BatchNorm` (PyTorch's).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax.heads.conv3d import conv3x3x3, conv_transpose3x3x3
from sand_jax.heads.cost_volume import POOLINGS, cost_volume
from sand_jax.nn.network import BatchNorm
from sand_jax.nn.resample import resize_axis_align_corners

__all__ = [
    "DisparityNet", "Hourglass", "StackedHourglass", "check_sizes", "disparity_regression",
    "init_net", "soft_argmin", "upsample_volume", "level_operator", "DISPARITY_LEVELS",
]

# PSMNet's Conv3d initialisation: normal(0, sqrt(2 / n)), n = k^3 * out_channels (fan-out).
_KERNEL_INIT = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


class Conv3d(nn.Module):
    """A bias-free 3x3x3 convolution, zero padding 1 (:mod:`sand_jax.heads.conv3d`: fast on
    XLA:CPU), stride 1 or 2, or the stride-2 transposed convolution (``transpose``)."""

    features: int
    stride: int = 1
    transpose: bool = False
    impl: str = "matmul"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", _KERNEL_INIT, (3, 3, 3, x.shape[-1], self.features), jnp.float32)
        if self.transpose:
            return conv_transpose3x3x3(x, kernel, impl=self.impl)
        return conv3x3x3(x, kernel, self.stride, impl=self.impl)


class ConvBN3d(nn.Module):
    """3x3x3 convolution (no bias, zero padding 1) then batch norm, optionally ReLU."""

    features: int
    stride: int = 1
    relu: bool = True
    impl: str = "matmul"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        x = Conv3d(self.features, self.stride, impl=self.impl, name="conv")(x)
        x = BatchNorm(name="bn")(x, train)
        return nn.relu(x) if self.relu else x


class DeconvBN3d(nn.Module):
    """Stride-2 3x3x3 transposed convolution that doubles each axis (PyTorch's ``padding=1,
    output_padding=1``), then batch norm."""

    features: int
    impl: str = "matmul"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        x = Conv3d(self.features, transpose=True, impl=self.impl, name="conv")(x)
        return BatchNorm(name="bn")(x, train)


class Hourglass(nn.Module):
    """One PSMNet hourglass: ``(x, presqu, postsqu) -> (out, pre, post)`` (module docstring)."""

    width: int
    impl: str = "matmul"

    @nn.compact
    def __call__(self, x, presqu, postsqu, train: bool):
        w2, impl = 2 * self.width, self.impl
        out = ConvBN3d(w2, stride=2, impl=impl, name="conv1")(x, train)
        pre = ConvBN3d(w2, relu=False, impl=impl, name="conv2")(out, train)
        pre = nn.relu(pre + postsqu if postsqu is not None else pre)
        out = ConvBN3d(w2, stride=2, impl=impl, name="conv3")(pre, train)
        out = ConvBN3d(w2, impl=impl, name="conv4")(out, train)
        up = DeconvBN3d(w2, impl=impl, name="conv5")(out, train)
        post = nn.relu(up + (presqu if presqu is not None else pre))
        out = DeconvBN3d(self.width, impl=impl, name="conv6")(post, train)
        return out, pre, post


class StackedHourglass(nn.Module):
    """Cost volume ``(B, D', H', W', 2C)`` -> three accumulated outputs ``(B, D', H', W', out_channels)``.

    ``D'``, ``H'`` and ``W'`` must be multiples of 4 (two stride-2 levels); ``skip``, when given,
    is ``(B, H', W', Cs)``. Returns a tuple of the three intermediate outputs, the last one the
    final output. ``conv_impl``: :data:`sand_jax.heads.conv3d.CONV_IMPLS`.
    """

    width: int = 32
    out_channels: int = 1
    conv_impl: str = "matmul"

    @nn.compact
    def __call__(self, volume: jax.Array, skip: jax.Array | None = None, train: bool = False):
        if volume.ndim != 5 or any(n % 4 for n in volume.shape[1:4]):
            raise ValueError(f"StackedHourglass: volume must be (B, D', H', W', C) with D', H', W' multiples of 4; got {volume.shape}")
        if skip is not None and (skip.ndim != 4 or skip.shape[:3] != (volume.shape[0], *volume.shape[2:4])):
            raise ValueError(f"StackedHourglass: skip must be (B, H', W', Cs) = {(volume.shape[0], *volume.shape[2:4])} + (Cs,); got {skip.shape}")
        w, impl = self.width, self.conv_impl
        cost0 = ConvBN3d(w, impl=impl, name="dres0_0")(volume, train)
        cost0 = ConvBN3d(w, impl=impl, name="dres0_1")(cost0, train)
        res = ConvBN3d(w, impl=impl, name="dres1_0")(cost0, train)
        cost0 = ConvBN3d(w, relu=False, impl=impl, name="dres1_1")(res, train) + cost0
        out1, pre1, post1 = Hourglass(w, impl=impl, name="dres2")(cost0, None, None, train)
        out1 = out1 + cost0
        out2, _, post2 = Hourglass(w, impl=impl, name="dres3")(out1, pre1, post1, train)
        out2 = out2 + cost0
        out3, _, _ = Hourglass(w, impl=impl, name="dres4")(out2, pre1, post2, train)
        out3 = out3 + cost0
        if skip is not None:
            early = nn.Dense(w, use_bias=False, name="skip")(skip)[:, None]  # broadcast over D'
            out1, out2, out3 = out1 + early, out2 + early, out3 + early
        outputs, previous = [], None
        for k, out in enumerate((out1, out2, out3), start=1):
            h = ConvBN3d(w, impl=impl, name=f"classif{k}_0")(out, train)
            c = Conv3d(self.out_channels, impl=impl, name=f"classif{k}_1")(h)
            previous = c if previous is None else c + previous
            outputs.append(previous)
        return tuple(outputs)


DISPARITY_LEVELS = ("align_corners", "exact")


def level_operator(n_levels: int, n_out: int, step: int) -> np.ndarray:
    """``(n_out, n_levels)`` linear interpolation that reads full-resolution disparity ``d`` at
    level ``d / step`` of a volume whose level ``k`` compares shift ``k * step`` (as
    :func:`cost_volume` builds it), clamped to the last level above ``(n_levels - 1) * step``."""
    pos = np.minimum(np.arange(n_out, dtype=np.float64) / step, n_levels - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n_levels - 1)
    op = np.zeros((n_out, n_levels))
    np.add.at(op, (np.arange(n_out), lo), 1.0 - (pos - lo))
    np.add.at(op, (np.arange(n_out), hi), pos - lo)
    return op.astype(np.float32)


def upsample_volume(x: jax.Array, dhw: tuple[int, int, int], levels: str = "align_corners") -> jax.Array:
    """Trilinear resize of ``(B, D', H', W')`` to ``(B, D, H, W)``.

    ``levels`` places the disparity axis: ``align_corners`` as PSMNet's ``F.upsample`` (level
    ``k`` lands at ``k (D - 1) / (D' - 1)``: ``4.43 k`` for ``D`` = 32, ``4.06 k`` for PSMNet's
    192) or ``exact`` (level ``k`` at its shift ``k D / D'``, :func:`level_operator`). Height
    and width are align-corners either way.
    """
    if x.ndim != 4:
        raise ValueError(f"upsample_volume: expected (B, D', H', W'); got shape {x.shape}")
    if levels not in DISPARITY_LEVELS:
        raise ValueError(f"upsample_volume: levels {levels!r} is not one of {DISPARITY_LEVELS}")
    d_out = int(dhw[0])
    if levels == "exact":
        if d_out % x.shape[1]:
            raise ValueError(f"upsample_volume: exact levels need D = {d_out} to be a multiple of D' = {x.shape[1]}")
        op = jnp.asarray(level_operator(x.shape[1], d_out, d_out // x.shape[1]), x.dtype)
        x = jnp.einsum("dk,bkhw->bdhw", op, x)
    else:
        x = resize_axis_align_corners(x, 1, d_out)
    for axis, n in zip((2, 3), dhw[1:]):
        x = resize_axis_align_corners(x, axis, int(n))
    return x


def disparity_regression(scores: jax.Array, axis: int = 1) -> jax.Array:
    """``sum_d d * softmax(scores)_d`` along ``axis`` (PSMNet's ``disparityregression`` of
    ``softmax(c)``): the expected disparity under the scores' distribution over levels
    ``0 .. D - 1``. ``scores (..., D, ...)`` -> the same shape without ``axis``."""
    p = jax.nn.softmax(scores, axis=axis)
    d = jnp.arange(scores.shape[axis], dtype=p.dtype)
    shape = [1] * scores.ndim
    shape[axis] = -1
    return jnp.sum(p * d.reshape(shape), axis=axis)


def soft_argmin(cost: jax.Array, axis: int = 1) -> jax.Array:
    """The soft argmin of a matching cost (GC-Net, Kendall et al. 2017):
    ``sum_d d * softmax(-cost)_d`` along ``axis``."""
    return disparity_regression(-cost, axis=axis)


def check_sizes(image_hw: tuple[int, int], max_disparity: int, downsample: int) -> None:
    """Raises ValueError unless ``H``, ``W`` and ``max_disparity`` are multiples of
    ``4 * downsample`` (the volume's axes must halve twice in the hourglass)."""
    unit = 4 * int(downsample)
    h, w = image_hw
    if h % unit or w % unit or max_disparity % unit or max_disparity < unit:
        raise ValueError(
            f"image H, W = {h}, {w} and max_disparity {max_disparity} must be positive multiples "
            f"of 4 * downsample = {unit}"
        )


# The score of levels whose match x - d leaves the image, where the distance prior is on: the
# softmax gives them no weight, and no arithmetic touches an infinite value (finite gradients).
OUTSIDE_SCORE = -1e9


def distance_prior(f1: jax.Array, f2: jax.Array, max_disparity: int, scale: jax.Array) -> jax.Array:
    """The WTA matching cost as a score volume: ``-scale * ||F1(x, y) - F2(x - d, y)|| / m(x, y)``.

    ``m(x, y)`` is the pixel's mean distance over the levels inside the image (a per-pixel
    normalisation: the argmax, i.e. the WTA disparity of :func:`sand_jax.stereo.wta_disparity`,
    is unchanged, and ``scale`` does not depend on the descriptors' magnitude). Levels with
    ``x - d < 0`` get :data:`OUTSIDE_SCORE`.

    Args:
      f1, f2: ``(B, H, W, C)`` left and right features at full resolution.
      max_disparity: ``D``, levels ``0 .. D - 1``.
      scale: a positive scalar (the sharpness; large: the softmax is the WTA choice).

    Returns:
      ``(B, D, H, W)`` float32 scores (add to a network's scores before the soft argmin).
    """
    b, h, w, _ = f1.shape
    levels = []
    for d in range(int(max_disparity)):
        shifted = jnp.pad(f2, ((0, 0), (0, 0), (d, 0), (0, 0)))[:, :, :w] if d else f2
        levels.append(jnp.sum(jnp.square(f1 - shifted), axis=-1))
    squared = jnp.stack(levels, axis=1)  # (B, D, H, W)
    inside = (jnp.arange(w)[None, :] >= jnp.arange(int(max_disparity))[:, None])[None, :, None, :]
    # sqrt with a floor: its gradient at an exact match (distance 0) would be infinite.
    dist = jnp.sqrt(jnp.maximum(jnp.where(inside, squared, 1.0), 1e-12))
    dist = jnp.where(inside, dist, 0.0)
    mean = jnp.sum(dist, axis=1, keepdims=True) / jnp.sum(inside, axis=1, keepdims=True)
    return jnp.where(inside, -scale * dist / (mean + 1e-6), OUTSIDE_SCORE)


class DisparityNet(nn.Module):
    """Features of a rectified pair -> disparity: volume, stacked hourglass, soft argmin.

    Attributes:
      max_disparity: ``D`` (full resolution), a multiple of ``4 * downsample``.
      width: the hourglass width (PSMNet: 32).
      downsample: the volume's resolution factor (PSMNet: 4).
      pooling: how the features are reduced for the volume (``POOLINGS``).
      conv_impl: the 3-D convolutions (:data:`sand_jax.heads.conv3d.CONV_IMPLS`).
      distance_prior: add :func:`distance_prior` (the full-resolution WTA cost, with a learned
        sharpness ``prior_log_scale``, initially ``log 10``) to each output's upsampled scores
        before the soft argmin: the head starts from a soft WTA and learns what to change
        (not in the paper or PSMNet; off by default).
      disparity_levels: where the volume's levels land on the full-resolution disparity axis
        (:func:`upsample_volume`: ``align_corners``, PSMNet's, or ``exact``).

    ``__call__(f1, f2, skip=None, train=False)``: ``f1``, ``f2`` ``(B, H, W, C)``, ``skip``
    ``(B, H / downsample, W / downsample, Cs)`` or None. Returns ``(3, B, H, W)`` float32
    disparities, the three intermediate outputs (the last is the prediction).
    """

    max_disparity: int = 192
    width: int = 32
    downsample: int = 4
    pooling: str = "average"
    conv_impl: str = "matmul"
    distance_prior: bool = False
    disparity_levels: str = "align_corners"

    @nn.compact
    def __call__(self, f1: jax.Array, f2: jax.Array, skip: jax.Array | None = None, train: bool = False) -> jax.Array:
        if f1.ndim != 4 or f1.shape != f2.shape:
            raise ValueError(f"DisparityNet: f1, f2 must be equal (B, H, W, C); got {f1.shape} and {f2.shape}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"DisparityNet: pooling {self.pooling!r} is not one of {POOLINGS}")
        b, h, w, _ = f1.shape
        check_sizes((h, w), self.max_disparity, self.downsample)
        volume = cost_volume(f1, f2, self.max_disparity, downsample=self.downsample, pooling=self.pooling)
        outputs = StackedHourglass(self.width, 1, conv_impl=self.conv_impl, name="hourglass")(volume, skip, train)
        scores = [upsample_volume(o[..., 0], (self.max_disparity, h, w), self.disparity_levels) for o in outputs]
        if self.distance_prior:
            log_scale = self.param("prior_log_scale", lambda _: jnp.full((), jnp.log(10.0), jnp.float32))
            prior = distance_prior(f1, f2, self.max_disparity, jnp.exp(log_scale))
            scores = [s + prior for s in scores]
        return jnp.stack([disparity_regression(s, axis=1) for s in scores])


def init_net(key: jax.Array, net: nn.Module, *inputs: jax.Array) -> dict:
    """``net.init`` for a head (``DisparityNet`` / ``SegmentationNet``) on example ``inputs``
    (``f1, f2[, skip]``), drawing the parameters from an RBG-PRNG key derived from ``key``.

    Why: Flax draws each parameter with its own threefry call, and XLA:CPU takes about 0.2 s to
    compile each (some 20 s for the ~80 tensors of the hourglass); ``RngBitGenerator`` compiles
    in a fraction of that. The result is a deterministic function of ``key``.

    Returns:
      ``{'params', 'batch_stats'}``.
    """
    rbg = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
    return _jitted_init(net)(rbg, *inputs)


@functools.lru_cache(maxsize=16)
def _jitted_init(net: nn.Module):
    # One compiled init per head configuration (a fresh jax.jit(net.init) would recompile).
    return jax.jit(net.init)
