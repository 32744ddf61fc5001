"""Align-corners linear resizes with gather-only gradients, and an upsample fused into a conv.

Every resize of the network is ``align_corners=True`` bilinear, separable into 1-D resizes.
A 1-D resize is a banded linear operator: output ``i`` is ``sum_t weight[i, t] * x[index[i, t]]``
with two taps. Its indices are static (known at trace time), so both the operator and its
transpose are written here as gathers with NumPy-precomputed taps (:class:`Banded`). JAX's own
gradient of a gather is a scatter-add, which XLA:CPU runs as a serial loop; the transpose as a
second gather runs at memory speed.

:func:`upsample_conv3x3` is the decoder's "resize the 1/4-scale features to 1/2 scale, then a
3x3 convolution" rewritten exactly. Both steps are linear, so with taps ``k = (ky, kx)``::

    conv3x3(U x, W) = sum_k S_k U (x W_k) = sum_ky R_h^(ky) ( sum_kx R_w^(kx) (x W_(ky, kx)) )

where ``S_k`` shifts by ``k - 1`` with zero fill (the conv's padding) and ``R^(k) = S_k U`` per
axis is again a banded operator. ``x W`` is one matmul at the *input* (1/4) resolution with
9x the output channels: 4x fewer multiply-adds than the convolution at 1/2 resolution, and
the 1/2-scale, 320-channel upsampled tensor (the largest activation of a training step) is
never formed. Results equal resize-then-convolve up to float rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


def align_corners_taps(
    n_in: int, n_out: int, start: int = 0, stop: int | None = None, shift: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(n, 2)`` and weights ``(n, 2)`` of a 1-D align-corners resize.

    Row ``r`` (``n = stop - start`` rows) is output sample ``i = start + r + shift`` of the
    resize ``n_in -> n_out``, i.e. input coordinate ``i * (n_in - 1) / (n_out - 1)``; rows whose
    ``i`` falls outside ``[0, n_out)`` are zero (a shifted resize with zero fill). Computed in
    float64 NumPy; the weights are returned as float32.
    """
    stop = n_out if stop is None else stop
    i = np.arange(start, stop, dtype=np.int64) + shift
    inside = (i >= 0) & (i < n_out)
    coord = i.clip(0, n_out - 1) * ((n_in - 1) / (n_out - 1)) if n_out > 1 else np.zeros(i.shape)
    lo = np.clip(np.floor(coord).astype(np.int64), 0, n_in - 1)
    hi = np.minimum(lo + 1, n_in - 1)
    frac = coord - lo
    weights = np.stack([1.0 - frac, frac], axis=1) * inside[:, None]
    return np.stack([lo, hi], axis=1), weights.astype(np.float32)


def _transpose_taps(index: np.ndarray, weights: np.ndarray, n_in: int):
    """The taps of the transposed operator: for each input, the outputs that read it."""
    sources: list[list[tuple[int, float]]] = [[] for _ in range(n_in)]
    for i, (row_index, row_weights) in enumerate(zip(index, weights)):
        for j, w in zip(row_index, row_weights):
            if w != 0.0:
                sources[j].append((i, float(w)))
    width = max(1, max(len(s) for s in sources))
    t_index = np.zeros((n_in, width), np.int64)
    t_weights = np.zeros((n_in, width), np.float32)
    for j, s in enumerate(sources):
        for t, (i, w) in enumerate(s):
            t_index[j, t], t_weights[j, t] = i, w
    return t_index, t_weights


def _gather_sum(x: jax.Array, axis: int, index: np.ndarray, weights: np.ndarray) -> jax.Array:
    """``y[..., i, ...] = sum_t weights[i, t] * x[..., index[i, t], ...]`` along ``axis``.

    Written as one gather per tap and an elementwise sum (not a gather + reduce over a tap
    axis) so that XLA:CPU emits a single loop fusion at memory speed.
    """
    n, taps = index.shape
    shape = (n,) + (1,) * (x.ndim - axis - 1)
    out = None
    for t in range(taps):
        g = jnp.take(x, jnp.asarray(index[:, t], jnp.int32), axis=axis, mode="clip")
        g = g * jnp.asarray(weights[:, t], x.dtype).reshape(shape)
        out = g if out is None else out + g
    return out


class Banded:
    """A static 1-D banded linear operator along one axis, differentiable by a gather.

    ``Banded(index, weights, n_in)(x, axis)`` maps ``x`` with ``n_in`` samples on ``axis`` to
    ``index.shape[0]`` samples. Build the align-corners ones with :func:`resize_operator`.
    """

    def __init__(self, index: np.ndarray, weights: np.ndarray, n_in: int):
        self.n_in, self.n_out = n_in, index.shape[0]
        t_index, t_weights = _transpose_taps(index, weights, n_in)

        @functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
        def apply(x, axis):
            return _gather_sum(x, axis, index, weights)

        def fwd(x, axis):
            return apply(x, axis), None

        def bwd(axis, _, g):
            return (_gather_sum(g, axis, t_index, t_weights),)

        apply.defvjp(fwd, bwd)
        self._apply = apply

    def __call__(self, x: jax.Array, axis: int) -> jax.Array:
        if x.shape[axis] != self.n_in:
            raise ValueError(f"expected {self.n_in} samples on axis {axis}, got shape {x.shape}")
        return self._apply(x, axis % x.ndim)


@functools.lru_cache(maxsize=None)
def resize_operator(
    n_in: int, n_out: int, start: int = 0, stop: int | None = None, shift: int = 0
) -> Banded:
    """The (cached) :class:`Banded` operator of :func:`align_corners_taps`."""
    index, weights = align_corners_taps(n_in, n_out, start, stop, shift)
    return Banded(index, weights, n_in)


def resize_axis_align_corners(
    x: jax.Array, axis: int, n_out: int, start: int = 0, stop: int | None = None
) -> jax.Array:
    """Align-corners linear resize of one axis to ``n_out`` samples, keeping outputs [start, stop).

    Keeping only a window lets the final upsample skip the padding border it would crop anyway.
    """
    n_in = x.shape[axis]
    if n_in == n_out and start == 0 and stop in (None, n_out):
        return x
    return resize_operator(n_in, n_out, start, stop)(x, axis)


def resize_align_corners(x: jax.Array, hw) -> jax.Array:
    """Bilinear resize of NHWC ``x`` to ``hw`` with ``align_corners=True`` semantics."""
    x = resize_axis_align_corners(x, 1, hw[0])
    return resize_axis_align_corners(x, 2, hw[1])


def upsample_conv3x3(x: jax.Array, w: jax.Array, out_hw, operand_dtype=None) -> jax.Array:
    """``conv3x3(resize_align_corners(x, out_hw), w)``, stride 1, zero padding 1, computed exactly
    without forming the upsampled input (module docstring).

    Args:
      x: ``(B, h, w, Ci)``.
      w: ``(3, 3, Ci, Co)`` (HWIO, cross-correlation as ``lax.conv_general_dilated``).
      out_hw: ``(H, W)``, the size of the upsampled map and of the output.
      operand_dtype: None (the default): the per-tap product in ``x``'s dtype at the highest
        precision. A low-precision dtype (bfloat16): both operands are cast to it and the
        product has a float32 result (``preferred_element_type``: XLA:CPU runs that natively,
        where it widens a bfloat16 product with a bfloat16 result to float32); the resizes and
        tap sums then run in float32 (``sand_jax.nn.precision``).

    Returns:
      ``(B, H, W, Co)``.
    """
    b, h, wd, ci = x.shape
    if w.shape[:3] != (3, 3, ci):
        raise ValueError(f"upsample_conv3x3: kernel {w.shape} does not fit input {x.shape}")
    co = w.shape[3]
    out_h, out_w = out_hw
    per_tap = jnp.transpose(w, (2, 0, 1, 3)).reshape(ci, 9 * co)  # columns ordered (ky, kx, co)
    if operand_dtype is None:
        y = jnp.dot(x.reshape(-1, ci), per_tap, precision=jax.lax.Precision.HIGHEST)
    else:
        y = jax.lax.dot_general(
            x.reshape(-1, ci).astype(operand_dtype), per_tap.astype(operand_dtype),
            (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32,
        )
    y = y.reshape(b, h, wd, 3, 3, co)
    out = None
    for ky in range(3):
        z = None
        for kx in range(3):
            t = resize_operator(wd, out_w, 0, out_w, kx - 1)(y[:, :, :, ky, kx], 2)
            z = t if z is None else z + t
        t = resize_operator(h, out_h, 0, out_h, ky - 1)(z, 1)
        out = t if out is None else out + t
    return out
