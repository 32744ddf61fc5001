"""The functional surface of the network: ``init``, ``features``, ``apply_train`` and ``sample``."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax.nn.conv import DEFAULT_CONV_IMPL, check_impl
from sand_jax.nn.inputs import (  # noqa: F401 (re-exported)
    VALUE_TOLERANCE, check_values, n_dims_of, prepare_images, standardizes_input,
)
from sand_jax.nn.network import BN_MOMENTUM, DEFAULT_PADDING, INPUT_MEAN, INPUT_STD, SandBranch
from sand_jax.nn.precision import compute_dtype
from sand_jax.tiling import features_tiled

Variables = dict[str, Any]

# Any small input initialises the same variables (they do not depend on the image size).
_INIT_HW = (64, 64)


def _module(
    variables: Variables,
    padding: int = DEFAULT_PADDING,
    bn_momentum: float = BN_MOMENTUM,
    conv_impl: str = DEFAULT_CONV_IMPL,
    dtype: str = "float32",
) -> SandBranch:
    """The module that matches ``variables`` (n_dims is read off the final kernel, input
    standardisation from the presence of ``params['input_norm']``)."""
    return SandBranch(
        n_dims=n_dims_of(variables), padding=padding, bn_momentum=bn_momentum,
        conv_impl=check_impl(conv_impl), dtype=compute_dtype(dtype),
        standardize_input=standardizes_input(variables),
    )


def init(
    key: jax.Array, n_dims: int = 32, *, padding: int = DEFAULT_PADDING, standardize_input: bool = False
) -> Variables:
    """Random variables for one SAND branch.

    Args:
      key: a PRNG key (``jax.random.key``).
      n_dims: descriptor channels.
      padding: the zero border of the network; the variables do not depend on it, so pass
        the same value to :func:`features` and :func:`apply_train`.
      standardize_input: add the input standardisation layer (beyond the paper:
        :class:`~sand_jax.nn.network.InputStandardization`, ``params['input_norm']``); every
        other variable is the same draw either way.

    Returns:
      ``{'params': ..., 'batch_stats': ...}``, a plain pytree of float32 arrays
      (He-normal convolutions, BN scale 1 / bias 0, running mean 0 / var 1, as PyTorch).
    """
    if int(n_dims) < 1:
        raise ValueError(f"n_dims must be positive, got {n_dims}")
    variables = dict(_jitted_init(int(n_dims), int(padding))(key))
    return with_input_standardization(variables) if standardize_input else variables


def with_input_standardization(variables: Variables) -> Variables:
    """``variables`` with the input standardisation layer at its initial values
    (:data:`~sand_jax.nn.network.INPUT_STD`, :data:`~sand_jax.nn.network.INPUT_MEAN`), or
    unchanged when they hold one already; every other array is shared, not copied."""
    if standardizes_input(variables):
        return variables
    layer = {"scale": jnp.asarray(INPUT_STD, jnp.float32), "bias": jnp.asarray(INPUT_MEAN, jnp.float32)}
    return {**variables, "params": {**variables["params"], "input_norm": layer}}


@functools.lru_cache(maxsize=16)
def _jitted_init(n_dims: int, padding: int):
    """One compiled initialiser per architecture (a fresh ``jax.jit`` per call recompiles)."""
    module = SandBranch(n_dims=n_dims, padding=padding)
    # The dummy image is made inside the traced function: built outside, it would be a tracer
    # when the first call happens under a transformation (e.g. jax.eval_shape) and be cached.
    return jax.jit(
        lambda key: module.init(key, jnp.zeros((1, *_INIT_HW, 3), jnp.float32), train=False)
    )


@functools.partial(jax.jit, static_argnames=("padding", "conv_impl", "dtype"))
def _features(
    variables: Variables, batch: jax.Array, padding: int, conv_impl: str, dtype: str
) -> jax.Array:
    module = _module(variables, padding, conv_impl=conv_impl, dtype=dtype)
    return module.apply(variables, batch, train=False)


def features(
    variables: Variables,
    images: Any,
    *,
    padding: int = DEFAULT_PADDING,
    conv_impl: str = DEFAULT_CONV_IMPL,
    dtype: Any = jnp.float32,
    tile: tuple[int, int] | None = None,
) -> jax.Array:
    """Dense SAND descriptors of one image or a batch, in inference mode (BN running stats).

    Pure and jit-compatible: ``jax.jit`` and ``jax.grad`` may wrap it (under a transformation
    only shapes and dtypes are checked; called directly, the values are checked too). Repeated
    calls with the same shapes reuse one compiled program.

    Args:
      variables: from :func:`init`, :func:`sand_jax.checkpoint.load` or ``load_torch``.
      images: ``(H, W, 3)`` or ``(B, H, W, 3)`` in [0, 1] (float) or uint8; grey ``(H, W)``
        or ``(..., 1)`` is replicated to three channels, RGBA ``(..., 4)`` drops alpha. Any
        H, W >= 1: where a pooling window is longer than the 1/4-scale map (inputs under about
        153 px on a side), that pyramid branch averages the whole axis.
      padding: the zero border (50 for the published weights).
      conv_impl: the convolutions' implementation (:data:`sand_jax.nn.conv.CONV_IMPLS`):
        ``'onednn'`` (the default: float32 convolutions and both gradients in oneDNN on CPUs,
        fast under XLA's default options; XLA's elsewhere), ``'custom'`` (XLA's convolutions
        with a reformulated weight gradient) or ``'xla'`` (XLA's own). The same outputs to
        float rounding.
      dtype: the compute dtype: ``jnp.float32`` (the default, the published arithmetic) or
        ``jnp.bfloat16`` (mixed precision: convolutions and activations in bfloat16,
        batch-norm arithmetic, weight gradients and the output in float32; see
        :mod:`sand_jax.nn.precision`). The variables stay float32 either way. A plain
        ``jax.jit(jax.grad(...))`` of the features needs no compiler options with the
        default ``conv_impl``; with ``'custom'`` pass
        ``compiler_options=sand_jax.nn.precision.compiler_options(image_hw)``.
      tile: ``(th, tw)`` output tiles: the same map computed tile by tile in bounded memory
        (:func:`sand_jax.tiling.features_tiled`; float32 only, not under ``jit``/``grad``).
        Two integers of at least ``sand_jax.tiling.MIN_TILE`` (128) px; anything else is a
        ValueError naming ``tile`` (:func:`sand_jax.tiling.check_tile`).
        None (the default): the whole image at once.

    Returns:
      float32 ``(H, W, n_dims)`` or ``(B, H, W, n_dims)``, whatever ``dtype``.

    Raises:
      ValueError: on any other shape (the message names it), an empty image, a non-image
        dtype, an unknown ``conv_impl`` or compute ``dtype``, non-finite weights, or float
        images that are not finite or leave [0, 1].
    """
    if tile is not None:
        if compute_dtype(dtype) != "float32":
            raise ValueError(f"features: tile= computes in float32 only, got dtype {jnp.dtype(dtype).name}")
        return features_tiled(variables, images, tile, padding=padding, conv_impl=conv_impl)
    batch, batched = prepare_images(images)
    conv_impl = check_impl(conv_impl)
    dtype = compute_dtype(dtype)
    check_values(variables, batch)
    dense = _features(variables, batch, int(padding), conv_impl, dtype)
    return dense if batched else dense[0]


def apply_train(
    variables: Variables,
    images: jax.Array,
    *,
    padding: int = DEFAULT_PADDING,
    bn_momentum: float = BN_MOMENTUM,
    conv_impl: str = DEFAULT_CONV_IMPL,
    dtype: Any = jnp.float32,
) -> tuple[jax.Array, Variables]:
    """Training-mode forward pass: BN uses batch statistics and updates the running ones.

    Args:
      variables: ``{'params', 'batch_stats'}``.
      images: float32 ``(B, H, W, 3)`` in [0, 1] (already prepared; no conversion here, so that
        the training step stays a single static program).
      padding: the zero border (50 for the published weights).
      bn_momentum: running-statistics momentum (Flax convention; 0.9 = PyTorch's 0.1).
      conv_impl: the convolutions' implementation, as in :func:`features` (default
        ``'onednn'``; ``train.main`` passes its config's, ``'custom'`` unless asked). It is
        read while tracing, so a caller that jits a step around this function fixes it in
        that compiled step.
      dtype: the compute dtype, ``jnp.float32`` (default) or ``jnp.bfloat16`` (mixed
        precision, as in :func:`features`): the batch statistics, their running updates, the
        weight gradients and ``dense`` stay float32, and so does the gradient with respect to
        the (float32) variables.

    Returns:
      ``(dense (B, H, W, n_dims) float32, new_batch_stats float32)``.
    """
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"apply_train expects (B, H, W, 3) images; got shape {images.shape}")
    dense, updates = _module(variables, padding, bn_momentum, conv_impl, compute_dtype(dtype)).apply(
        variables, images, train=True, mutable=["batch_stats"]
    )
    return dense, updates["batch_stats"]


def sample(dense: jax.Array, points: jax.Array) -> jax.Array:
    """Bilinear samples of a dense map at sub-pixel points.

    Points are ``(x, y)``: x to the right, y down, pixel centres at integers, so at an integer
    point the result equals ``dense[y, x]``. Points outside the map take the value of the
    nearest border (coordinates are clamped to [0, W - 1] x [0, H - 1]).

    Args:
      dense: ``(H, W, C)``, or ``(B, H, W, C)`` for a batch.
      points: ``(..., 2)`` with ``dense (H, W, C)``; ``(B, ..., 2)`` with a batched map.

    Returns:
      ``(..., C)`` or ``(B, ..., C)``, in ``dense``'s dtype.

    Raises:
      ValueError: on bad shapes, or (outside a transformation) non-finite points.
    """
    dense = jnp.asarray(dense)
    points = jnp.asarray(points)
    if points.ndim < 1 or points.shape[-1] != 2:
        raise ValueError(f"points must have a last axis of 2 (x, y); got shape {points.shape}")
    if not isinstance(points, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(points))):
        # A NaN coordinate would index the map at an arbitrary place, not fail.
        raise ValueError("points: hold non-finite coordinates (NaN or inf)")
    if dense.ndim == 4:
        if points.ndim < 2 or points.shape[0] != dense.shape[0]:
            raise ValueError(
                f"a batched dense map {dense.shape} needs points (B, ..., 2) with the same B; "
                f"got points of shape {points.shape}"
            )
        return jax.vmap(_sample_one)(dense, points)
    if dense.ndim != 3:
        raise ValueError(f"dense must be (H, W, C) or (B, H, W, C); got shape {dense.shape}")
    return _sample_one(dense, points)


def _sample_one(dense: jax.Array, points: jax.Array) -> jax.Array:
    h, w, c = dense.shape
    lead = points.shape[:-1]
    pts = points.reshape(-1, 2).astype(jnp.float32)
    x = jnp.clip(pts[:, 0], 0.0, w - 1)
    y = jnp.clip(pts[:, 1], 0.0, h - 1)
    x0 = jnp.clip(jnp.floor(x), 0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(y), 0, max(h - 2, 0))
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)
    x1 = jnp.minimum(x0 + 1, w - 1)
    y1 = jnp.minimum(y0 + 1, h - 1)
    flat = dense.reshape(h * w, c)
    v00 = flat[y0 * w + x0]
    v01 = flat[y0 * w + x1]
    v10 = flat[y1 * w + x0]
    v11 = flat[y1 * w + x1]
    # Weighted sums (not a + (b - a) * t) so that a weight of exactly 1 returns the sample
    # exactly, at the last row and column too.
    top = v00 * (1 - fx) + v01 * fx
    bottom = v10 * (1 - fx) + v11 * fx
    out = top * (1 - fy) + bottom * fy
    return out.reshape(*lead, c).astype(dense.dtype)


def normalize_groups(dense: jax.Array, group_sizes: tuple[int, ...]) -> jax.Array:
    """Scales every channel group of every descriptor to unit length.

    Args:
      dense: ``(..., C)`` descriptors.
      group_sizes: channel counts adding up to ``C`` (one group: the whole descriptor).

    Returns:
      ``(..., C)`` float32; each group's distances then lie in [0, 2]. A zero group stays zero.
    """
    dense = jnp.asarray(dense, jnp.float32)
    if sum(group_sizes) != dense.shape[-1] or min(group_sizes) < 1:
        raise ValueError(
            f"group_sizes {tuple(group_sizes)} must be positive and add up to the "
            f"{dense.shape[-1]} channels of dense {dense.shape}"
        )
    parts, start = [], 0
    for size in group_sizes:
        g = dense[..., start : start + size]
        parts.append(g / jnp.sqrt(jnp.sum(g * g, axis=-1, keepdims=True) + 1e-12))
        start += size
    return jnp.concatenate(parts, axis=-1)
