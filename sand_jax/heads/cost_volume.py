"""The concatenation cost volume of paper section 4 (eq. 9), built as PSMNet builds it.

For a rectified pair with left and right feature maps ``F1``, ``F2`` of ``C`` channels, the
volume at disparity level ``delta`` and pixel ``(x, y)`` is the concatenation::

    rho(x, y, delta) = [F1(x, y), F2(x - delta, y)]        (2C channels)

The paper writes ``F2(x + delta, y)``; with the left image as the reference, the KITTI and
Middlebury convention is ``x_right = x_left - d``, so this module uses ``x - delta`` for
``delta >= 0`` (the sign of :mod:`sand_jax.stereo`). Where ``x - delta < 0`` the right image
has no candidate and the *whole* ``2C`` vector is zero, as in PSMNet (Chang and Chen, CVPR 2018,
``models/stackhourglass.py``), which fills both halves only for ``x >= delta``.

PSMNet builds the volume at 1/4 resolution with ``D / 4`` levels (its features are 1/4 scale).
SAND features are full resolution, so :func:`cost_volume` first reduces both maps by
``downsample`` (4 by default): ``'average'`` pools each ``4 x 4`` block (every pixel
contributes, like the learned stride of PSMNet's extractor), ``'strided'`` keeps pixel
``(4i, 4j)``. Level ``delta`` of the reduced volume is the full-resolution disparity
``downsample * delta``.

Layout: ``(B, D', H', W', 2C)`` (PSMNet's ``(N, 2C, D, H, W)`` channels-last), so a Flax 3-D
convolution runs over ``(D', H', W')``.
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["POOLINGS", "cost_volume", "downsample_features"]

POOLINGS = ("average", "strided")


def _integer(name: str, value) -> int:
    """``value`` as an int, or a ValueError naming ``name``: 4.7 is not silently 4 (nor a bool 1)."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"cost_volume: {name} must be an integer, got {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError(f"cost_volume: {name} must be an integer, got {value!r}") from None


def downsample_features(features: jax.Array, factor: int, *, pooling: str = "average") -> jax.Array:
    """Reduces ``(B, H, W, C)`` features by ``factor`` on both image axes.

    Args:
      features: ``(B, H, W, C)`` with ``H`` and ``W`` multiples of ``factor``.
      factor: the reduction (1 returns ``features`` unchanged).
      pooling: ``'average'`` (mean of each ``factor x factor`` block) or ``'strided'`` (the
        block's top-left pixel).

    Returns:
      ``(B, H / factor, W / factor, C)``.
    """
    if features.ndim != 4:
        raise ValueError(f"downsample_features: features must be (B, H, W, C); got shape {features.shape}")
    if pooling not in POOLINGS:
        raise ValueError(f"downsample_features: pooling {pooling!r} is not one of {POOLINGS}")
    if isinstance(factor, (bool, np.bool_)):
        raise ValueError(f"downsample_features: factor must be an integer, got {factor!r}")
    try:
        factor = operator.index(factor)
    except TypeError:
        raise ValueError(f"downsample_features: factor must be an integer, got {factor!r}") from None
    b, h, w, c = features.shape
    if factor < 1 or h % factor or w % factor:
        raise ValueError(f"downsample_features: H, W = {h}, {w} must be multiples of factor {factor} >= 1")
    if factor == 1:
        return features
    if pooling == "strided":
        return features[:, ::factor, ::factor]
    return features.reshape(b, h // factor, factor, w // factor, factor, c).mean(axis=(2, 4))


def cost_volume(
    f1: jax.Array,
    f2: jax.Array,
    max_disparity: int,
    *,
    downsample: int = 4,
    pooling: str = "average",
) -> jax.Array:
    """The concatenation volume ``rho(x, y, delta) = [F1(x, y), F2(x - delta, y)]``.

    Pure and jittable (every check is on static shapes).

    Args:
      f1: ``(B, H, W, C)`` or ``(H, W, C)`` left (reference) features at full resolution.
      f2: the right features, the same shape.
      max_disparity: ``D``, full-resolution disparities ``0 .. D - 1``; an integer multiple of
        ``downsample`` (a float such as 4.7 is a ValueError, not truncated).
      downsample: the volume's resolution is ``1 / downsample`` (PSMNet: 4; 1 builds it at full
        resolution, e.g. on small crops).
      pooling: how the maps are reduced (:func:`downsample_features`).

    Returns:
      ``(B, D', H', W', 2C)`` (no batch axis for unbatched input) with ``D' = D / downsample``,
      ``H' = H / downsample``, ``W' = W / downsample``; channels ``[:C]`` are ``F1``,
      ``[C:]`` are ``F2`` shifted by ``delta``; zero where ``x - delta < 0``.
    """
    f1, f2 = jnp.asarray(f1), jnp.asarray(f2)
    if f1.shape != f2.shape or f1.ndim not in (3, 4):
        raise ValueError(f"cost_volume: f1 and f2 must be equal (B, H, W, C) or (H, W, C); got {f1.shape} and {f2.shape}")
    batched = f1.ndim == 4
    if not batched:
        f1, f2 = f1[None], f2[None]
    max_disparity = _integer("max_disparity", max_disparity)
    downsample = _integer("downsample", downsample)
    if downsample < 1 or max_disparity < downsample or max_disparity % downsample:
        raise ValueError(
            f"cost_volume: max_disparity {max_disparity} must be a positive multiple of downsample {downsample}"
        )
    f1 = downsample_features(f1, downsample, pooling=pooling)
    f2 = downsample_features(f2, downsample, pooling=pooling)
    levels = max_disparity // downsample
    w = f1.shape[2]
    slices = []
    for d in range(levels):
        # Shift the right map right by d columns with zero fill; x < d has no candidate.
        if d == 0:
            shifted, left = f2, f1
        elif d >= w:
            shifted, left = jnp.zeros_like(f2), jnp.zeros_like(f1)
        else:
            pad = jnp.zeros_like(f2[:, :, :d])
            shifted = jnp.concatenate([pad, f2[:, :, : w - d]], axis=2)
            left = jnp.concatenate([jnp.zeros_like(f1[:, :, :d]), f1[:, :, d:]], axis=2)
        slices.append(jnp.concatenate([left, shifted], axis=-1))
    volume = jnp.stack(slices, axis=1)
    return volume if batched else volume[0]
