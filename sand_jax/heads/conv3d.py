"""3x3x3 convolutions as sums of matrix products, for XLA:CPU.

XLA:CPU runs ``lax.conv_general_dilated`` in three dimensions, and above all its gradients,
far below its matmul speed (a width-16 hourglass on a 8x16x32 volume: about 1.2 s per gradient
on 2 cores). Written as shifted slices times per-tap kernels, the same convolution is a few
small GEMMs whose gradients are GEMMs, slices and pads. The taps along the last spatial axis
are concatenated on the channel axis first (3x the input in memory, not 27x as a full
im2col), so each convolution is 9 products with ``3 * Ci`` inputs.

Semantics (tested against ``lax.conv_general_dilated``): cross-correlation, zero padding 1,
``(B, D, H, W, Ci)`` inputs, ``(3, 3, 3, Ci, Co)`` kernels (DHWIO).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["CONV_IMPLS", "conv3x3x3", "conv_transpose3x3x3"]

# "matmul": the sums of products below (fast on XLA:CPU, slower to compile: ~17 s against ~5 s
# for a tiny hourglass gradient); "lax": XLA's own convolutions.
CONV_IMPLS = ("matmul", "lax")
_DIMS = ("NDHWC", "DHWIO", "NDHWC")


def _taps(xp: jax.Array, out_shape: tuple[int, int, int], stride: int, w: jax.Array) -> jax.Array:
    """``sum_{a,b,c} xp[a + s i, b + s j, c + s k] @ w[a, b, c]`` over a padded input ``xp``."""
    d, h, wd = out_shape
    s = stride
    span = lambda n, o: slice(o, o + s * (n - 1) + 1, s)  # noqa: E731
    # The three taps along the last axis side by side on the channel axis.
    cols = jnp.concatenate([xp[:, :, :, span(wd, c)] for c in range(3)], axis=-1)
    ci, co = w.shape[3], w.shape[4]
    out = None
    for a in range(3):
        for b in range(3):
            sl = cols[:, span(d, a), span(h, b)]
            y = jnp.dot(sl, w[a, b].reshape(3 * ci, co))
            out = y if out is None else out + y
    return out


def conv3x3x3(x: jax.Array, w: jax.Array, stride: int = 1, *, impl: str = "matmul") -> jax.Array:
    """``(B, D, H, W, Ci)`` -> ``(B, ceil(D / s), ceil(H / s), ceil(W / s), Co)``: a 3x3x3
    cross-correlation with zero padding 1 and stride ``s`` in {1, 2} (PyTorch's ``Conv3d(k=3,
    padding=1, stride=s)``); ``impl`` one of ``CONV_IMPLS``."""
    if x.ndim != 5 or w.shape[:3] != (3, 3, 3) or w.shape[3] != x.shape[-1] or stride not in (1, 2):
        raise ValueError(f"conv3x3x3: x (B, D, H, W, Ci), w (3, 3, 3, Ci, Co), stride 1 or 2; got {x.shape}, {w.shape}, {stride}")
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv3x3x3: impl {impl!r} is not one of {CONV_IMPLS}")
    if impl == "lax":
        return jax.lax.conv_general_dilated(x, w, (stride,) * 3, ((1, 1),) * 3, dimension_numbers=_DIMS)
    out_shape = tuple((n - 1) // stride + 1 for n in x.shape[1:4])
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)))
    return _taps(xp, out_shape, stride, w)


def conv_transpose3x3x3(x: jax.Array, w: jax.Array, *, impl: str = "matmul") -> jax.Array:
    """``(B, D, H, W, Ci)`` -> ``(B, 2D, 2H, 2W, Co)``: the stride-2 transposed convolution of
    PyTorch's ``ConvTranspose3d(k=3, stride=2, padding=1, output_padding=1)``, up to the kernel's
    flip (the kernel is learned): the input dilated by 2 (zeros between samples), padded by 1
    before and 2 after, then a 3x3x3 correlation."""
    if x.ndim != 5 or w.shape[:3] != (3, 3, 3) or w.shape[3] != x.shape[-1]:
        raise ValueError(f"conv_transpose3x3x3: x (B, D, H, W, Ci), w (3, 3, 3, Ci, Co); got {x.shape}, {w.shape}")
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_transpose3x3x3: impl {impl!r} is not one of {CONV_IMPLS}")
    if impl == "lax":
        return jax.lax.conv_transpose(x, w, (2, 2, 2), ((1, 2),) * 3, dimension_numbers=_DIMS)
    cfg = [(0, 0, 0)] + [(1, 2, 1)] * 3 + [(0, 0, 0)]
    xp = jax.lax.pad(x, jnp.zeros((), x.dtype), cfg)
    return _taps(xp, tuple(2 * n for n in x.shape[1:4]), 1, w)
