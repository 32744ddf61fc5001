"""A bias-free NHWC/HWIO convolution whose weight gradient runs fast on XLA:CPU.

Forward and input gradient are exactly what ``lax.conv_general_dilated`` and its autodiff
give. Only the *weight* gradient is reformulated (``jax.custom_vjp``). On XLA:CPU the default
weight gradient of a 3x3 conv transposes the activation to (Ci, H, W, B) and the output
gradient to (H, W, B, Co) with XLA's loop-emitted transposes, which take longer than the
convolution itself, then runs a convolution with batch and feature roles swapped. Here:

- the activation is moved to channel-major (Ci, B, Hp, Wp) by a product with the identity,
  which XLA:CPU hands to its matmul library (faster than its transpose; exact:
  every output is one input times 1 plus zeros);
- the batch is stacked along the rows, (Ci, B*Hq, Wp, 1), so the output gradient needs no
  transpose at all: it is only zero-padded onto the same grid and used as the (huge) kernel
  ``(rows, Wo, 1, Co)`` of a forward convolution whose output is the (Ci, k, k, Co) weight
  gradient (window strides = dilation, kernel dilation = stride);
- strided k x k convolutions (two in the network) keep XLA's weight gradient, which is
  faster than the grid form with a dilated kernel;
- 1x1 convolutions are a matmul ``x^T g`` over pixels: the operand with fewer channels is
  moved to channel-major by the same identity product, and the product is then a plain
  (M, P) @ (P, N) matmul.

Mixed precision: given a bfloat16 ``x`` and a float32 ``w``, the convolution runs in
bfloat16 (``w`` cast inside), and the weight gradient is accumulated and returned in float32
(``preferred_element_type``), so it is never rounded to bfloat16; the input gradient is
bfloat16. With float32 operands nothing of this applies: the arithmetic is unchanged.

``conv2d(..., impl="xla")`` is the plain ``lax.conv_general_dilated`` (XLA's own gradient),
kept for A/B benchmarks. ``impl="onednn"`` (:data:`DEFAULT_CONV_IMPL`, the library's default)
sends float32 convolutions and both their gradients to oneDNN on CPUs
(:mod:`sand_jax.nn.onednn`), fast under XLA's default options; elsewhere it is ``custom``.
The implementation is an explicit argument, not a process-wide
setting: it is part of what a caller traces (``SandBranch.conv_impl``, the ``conv_impl``
keyword of :func:`sand_jax.features` and :func:`sand_jax.apply_train`), so every compiled
program records the implementation it was built with.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
from jax import lax

from sand_jax.nn import onednn

_DN = ("NHWC", "HWIO", "NHWC")
# ``custom``: the reformulated weight gradient (the default); ``xla``: XLA's own autodiff;
# ``onednn``: float32 convolutions and both gradients as oneDNN custom calls on CPUs (below).
CONV_IMPLS = ("custom", "xla", "onednn")
# The library's default (sand_jax.features, apply_train, SandBranch): fast gradients under
# XLA's default options on CPUs, XLA's own float32 convolutions elsewhere. The trainers pin
# their own (train.config's conv_impl) so that recorded recipes keep their arithmetic.
DEFAULT_CONV_IMPL = "onednn"


def check_impl(impl: str) -> str:
    """``impl`` if it names a convolution implementation, else a ValueError naming it."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {impl!r}")
    return impl


def _fwd_conv(x, w, stride, dilation, padding):
    return lax.conv_general_dilated(
        x, w, (stride, stride), padding, rhs_dilation=(dilation, dilation), dimension_numbers=_DN
    )


def _acc(dtype):
    """``preferred_element_type`` of a weight-gradient product: float32 for low-precision
    operands, ``None`` (the operands' own type, the float32 programs unchanged) otherwise."""
    return jnp.float32 if jnp.dtype(dtype) != jnp.float32 else None


def _channel_major(a: jax.Array) -> jax.Array:
    """``(..., C)`` -> ``(C, ...)`` as ``eye(C) @ a^T`` (a matmul, not an XLA transpose)."""
    c = a.shape[-1]
    flat = a.reshape(-1, c)
    eye = jnp.eye(c, dtype=a.dtype)
    out = lax.dot_general(eye, flat, (((1,), (1,)), ((), ())), precision=lax.Precision.HIGHEST)
    return out.reshape(c, *a.shape[:-1])


def _weight_grad_1x1(x, g, stride):
    if stride > 1:
        x = x[:, ::stride, ::stride]
    ci, co = x.shape[-1], g.shape[-1]
    hp = lax.Precision.HIGHEST
    # Low-precision operands are widened to float32 here: XLA:CPU has no bf16 x bf16 -> f32
    # matmul for every layout (DotThunk refuses it), and it would widen a bf16 one anyway.
    f = (lambda a: a.astype(jnp.float32)) if _acc(x.dtype) is not None else (lambda a: a)
    if ci <= co:
        xt = _channel_major(x).reshape(ci, -1)  # (Ci, P)
        dw = lax.dot_general(f(xt), f(g.reshape(-1, co)), (((1,), (0,)), ((), ())), precision=hp)
    else:
        gt = _channel_major(g).reshape(co, -1)  # (Co, P)
        dw = lax.dot_general(f(gt), f(x.reshape(-1, ci)), (((1,), (0,)), ((), ())), precision=hp).T
    return dw.reshape(1, 1, ci, co)


def _weight_grad_grid(x, g, k, stride, dilation, padding):
    """dW[kh, kw] = sum_{b,y,x} xpad[b, y*s + kh*d, x*s + kw*d] g[b, y, x] as one forward conv."""
    b, h, w, ci = x.shape
    _, ho, wo, co = g.shape
    s, d = stride, dilation
    (pt, pb), (pl, pr) = padding
    hp = h + pt + pb
    hq = -(-hp // s) * s  # rows per image on the stacked grid, a multiple of the stride
    xp = jnp.pad(x, ((0, 0), (pt, pb + hq - hp), (pl, pr), (0, 0)))
    wp = w + pl + pr
    # Kernel rows: image i's output rows sit at i * hq / s + y (y < ho), zeros in between.
    rows = (b - 1) * (hq // s) + ho
    gk = jnp.pad(g, ((0, 0), (0, hq // s - ho), (0, 0), (0, 0))).reshape(b * (hq // s), wo, 1, co)[:rows]
    need_h = (k - 1) * d + (rows - 1) * s + 1
    need_w = (k - 1) * d + (wo - 1) * s + 1
    lhs = _channel_major(xp).reshape(ci, b * hq, wp, 1)[:, :need_h, :need_w]
    out = lax.conv_general_dilated(
        lhs, gk, (d, d), "VALID", rhs_dilation=(s, s), dimension_numbers=_DN,
        precision=lax.Precision.HIGHEST, preferred_element_type=_acc(x.dtype),
    )  # (Ci, k, k, Co)
    return jnp.transpose(out, (1, 2, 0, 3))


def _weight_grad_strided(x, g, w_shape, stride, dilation, padding):
    """XLA's weight gradient of a strided convolution (the transposed conv that
    ``jax.vjp`` emits: batch and feature roles swapped), accumulated in float32."""
    # dW[kh, kw, ci, co] = sum_{b,y,x} xpad[b, y*s + kh*d, x*s + kw*d, ci] g[b, y, x, co]:
    # a convolution of x (features as batch) with g as the kernel, dilated by the stride.
    k = w_shape[0]
    (pt, pb), (pl, pr) = padding
    _, ho, wo, _ = g.shape
    s, d = stride, dilation
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    need_h = (k - 1) * d + (ho - 1) * s + 1
    need_w = (k - 1) * d + (wo - 1) * s + 1
    xp = xp[:, :need_h, :need_w]
    out = lax.conv_general_dilated(
        xp, g, (d, d), "VALID", rhs_dilation=(s, s),
        dimension_numbers=("CHWN", "IHWO", "HWNC"),  # (batch = Ci) x (kernel HW, in = B, out = Co)
        precision=lax.Precision.HIGHEST, preferred_element_type=_acc(x.dtype),
    )  # (k, k, Ci, Co)
    return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_custom(x, w, stride, dilation, padding):
    return _fwd_conv(x, w.astype(x.dtype), stride, dilation, padding)


def _conv_custom_fwd(x, w, stride, dilation, padding):
    return _conv_custom(x, w, stride, dilation, padding), (x, w)


def _conv_custom_bwd(stride, dilation, padding, res, g):
    x, w = res  # w in its own (float32) dtype; x, g in the compute dtype
    wc = w.astype(x.dtype)
    _, vjp_x = jax.vjp(lambda x_: _fwd_conv(x_, wc, stride, dilation, padding), x)
    (dx,) = vjp_x(g)
    k = w.shape[0]
    if k == 1 and padding == ((0, 0), (0, 0)):
        dw = _weight_grad_1x1(x, g, stride)
    elif stride == 1:
        dw = _weight_grad_grid(x, g, k, stride, dilation, padding)
    else:
        # Strided k x k: the grid formulation needs a dilated kernel there, which is slower
        # than XLA's own weight gradient; keep XLA's.
        if x.dtype == w.dtype:
            _, vjp_w = jax.vjp(lambda w_: _fwd_conv(x, w_, stride, dilation, padding), w)
            (dw,) = vjp_w(g)
        else:
            dw = _weight_grad_strided(x, g, w.shape, stride, dilation, padding)
    return dx, dw.astype(w.dtype)


_conv_custom.defvjp(_conv_custom_fwd, _conv_custom_bwd)


@functools.cache
def _warn_no_onednn(reason: str) -> None:
    warnings.warn(f"bfloat16 convolutions run on XLA's float32 path (no faster than float32): {reason}",
                  RuntimeWarning, stacklevel=3)


def _bf16_on_cpu(x, w, stride, dilation, padding, xla_fn):
    """A bfloat16 convolution with a float32 result: oneDNN's (sand_jax.nn.onednn) when compiled
    for a CPU and the custom calls are available (its float32 accumulator, unrounded: batch
    norm reads float32 anyway, and a rounded result would cost a separate convert pass
    before each batch norm's reductions), ``xla_fn`` rounded to bfloat16 and widened on other
    platforms (GPUs run bfloat16 convolutions natively)."""
    xla_f32 = lambda x_, w_: xla_fn(x_, w_).astype(jnp.float32)  # noqa: E731
    reason = onednn.unavailable()
    if reason is not None:
        _warn_no_onednn(reason)
        return xla_f32(x, w)
    return lax.platform_dependent(
        x, w,
        cpu=lambda x_, w_: onednn.conv2d(x_, w_, stride, dilation, padding, out_dtype=jnp.float32),
        default=xla_f32,
    )


def _float32_on_cpu(x, w, stride, dilation, padding):
    """A float32 convolution through oneDNN (``sand_jax.nn.onednn``) where the program is compiled
    for a CPU and the custom calls build here, else ``custom`` (GPUs, no oneDNN or compiler).

    Why: XLA:CPU's own float32 convolution gradients are slow under its default options
    (its YNNPACK backward convolutions; 2.15x PyTorch's time for a user's gradient of
    ``features``, docs/performance.md), and fast ones need ``precision.compiler_options``.
    oneDNN is what PyTorch runs, so no option is needed. Float32 needs no special
    instructions, only the build (``onednn.build_problem``)."""
    custom = lambda x_, w_: _conv_custom(x_, w_, stride, dilation, padding)  # noqa: E731
    if onednn.build_problem() is not None:
        return custom(x, w)
    return lax.platform_dependent(
        x, w, cpu=lambda x_, w_: onednn.conv2d(x_, w_, stride, dilation, padding), default=custom)


def conv2d(x, w, stride: int = 1, dilation: int = 1, padding=None, impl: str = "custom"):
    """NHWC ``x`` * HWIO ``w``, square ``stride`` / ``dilation``, explicit ``padding``
    ``((top, bottom), (left, right))`` (default: PyTorch's ``dilation * (k - 1) // 2``);
    ``impl`` in :data:`CONV_IMPLS` picks the implementation: ``custom`` and ``xla`` differ only
    in the weight gradient, ``onednn`` runs float32 in oneDNN (below); the outputs agree to
    float rounding.

    A bfloat16 ``x`` with ``impl='custom'`` runs, on a CPU, all three convolutions of its
    gradient in oneDNN (:mod:`sand_jax.nn.onednn`: XLA:CPU would widen them to float32), with
    the same semantics (operands rounded to bfloat16, float32 accumulation, float32 weight
    gradient); where oneDNN is not available it warns once and keeps XLA's path.
    ``impl='onednn'`` does the same for float32 (forward, input and weight gradient in oneDNN
    on CPUs, ``custom`` elsewhere or where the custom calls do not build); with bfloat16 it is
    ``custom``'s oneDNN path."""
    k = w.shape[0]
    if padding is None:
        p = dilation * (k - 1) // 2
        padding = ((p, p), (p, p))
    padding = tuple(tuple(int(v) for v in pair) for pair in padding)
    stride, dilation = int(stride), int(dilation)
    if check_impl(impl) == "xla":
        return _fwd_conv(x, w.astype(x.dtype), stride, dilation, padding)
    if impl == "onednn" and jnp.dtype(x.dtype) == jnp.float32 and jnp.dtype(w.dtype) == jnp.float32:
        return _float32_on_cpu(x, w, stride, dilation, padding)
    if jnp.dtype(x.dtype) == jnp.bfloat16:
        return _bf16_on_cpu(x, w, stride, dilation, padding,
                            lambda x_, w_: _conv_custom(x_, w_, stride, dilation, padding))
    return _conv_custom(x, w, stride, dilation, padding)
