"""oneDNN convolutions on XLA:CPU: bfloat16 convolutions that run in bfloat16, and float32
convolutions whose gradients are fast under XLA's default options.

XLA:CPU (jaxlib 0.10) widens every bfloat16 convolution to float32, so without this module a
bfloat16 SAND branch is no faster on a CPU than a float32 one. Here the three convolutions of
a training step (forward, input gradient, weight gradient) are XLA FFI custom calls into
oneDNN, the library PyTorch's CPU convolutions use, which runs bfloat16 on AMX and
AVX512-BF16. Float32 convolutions (``conv_impl='onednn'``) go the same way, so that their
gradients need no XLA options to be fast. Activations stay in XLA's NHWC buffers (oneDNN
reads them in place) except where :data:`LAYOUTS` says a convolution reads them reordered
(the float32 weight gradient); kernels (HWIO) are reordered to oneDNN's blocked layout per
call.

Where it comes from: oneDNN is the ``onednn-cpu-gomp`` wheel (a default dependency on x86-64
Linux), its headers ``onednn-devel-cpu-gomp``. The
custom calls (``sand_jax/nn/csrc/onednn_conv.cc``) are compiled with the system's C++ compiler
(``$CXX``, else ``g++``) on first use, against the installed jaxlib's FFI headers, into
``$SAND_JAX_CACHE`` (default ``~/.cache/sand_jax``), named by a digest of the source, the
compiler command and the jaxlib version, so a changed source or jaxlib gets its own build; a
cached library is checked against the size and SHA-256 its build recorded before it is loaded,
and rebuilt with a warning where it is damaged (:mod:`sand_jax._native`).
:func:`unavailable` says why the path cannot be used (no oneDNN, no compiler, a failed
build); the network then keeps XLA's convolutions (``sand_jax.nn.conv``).

Semantics equal ``lax.conv_general_dilated`` on the same operands with float32
accumulation: the forward and input gradient are rounded once to the operands' type, the
weight gradient is accumulated over all pixels and returned in float32.
"""

from __future__ import annotations

import ctypes
import functools
import sys
import sysconfig
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import _native

_SOURCE = Path(__file__).with_name("csrc") / "onednn_conv.cc"
_TARGETS = {
    "fwd": "sand_onednn_conv_forward",
    "bwd_data": "sand_onednn_conv_backward_data",
    "bwd_weights": "sand_onednn_conv_backward_weights",
}
_SYMBOLS = {"fwd": "SandConvForward", "bwd_data": "SandConvBackwardData", "bwd_weights": "SandConvBackwardWeights"}
# dnnl_cpu_isa_t values (oneDNN 3.2, dnnl_types.h) of the names the reports print.
_ISA_NAMES = {
    0x0: "default", 0x1: "sse41", 0x3: "avx", 0x7: "avx2", 0xF: "avx2_vnni",
    0x1F: "avx2_vnni_2", 0x27: "avx512_core", 0x67: "avx512_core_vnni",
    0xE7: "avx512_core_bf16", 0x3E7: "avx512_core_amx", 0x1EF: "avx512_core_fp16",
    0xFEF: "avx512_core_amx_fp16",
}


class OneDNNUnavailable(RuntimeError):
    """The oneDNN custom calls cannot be built or loaded here (the message says why)."""


def _onednn_prefix() -> Path | None:
    """The install prefix holding oneDNN's headers and ``libdnnl.so.3`` (the wheels' data
    scheme: ``<prefix>/include``, ``<prefix>/lib``), or None."""
    for root in (sysconfig.get_paths()["data"], sys.prefix, "/usr/local", "/usr"):
        p = Path(root)
        if (p / "include/oneapi/dnnl/dnnl.hpp").is_file() and any(
            (p / lib / "libdnnl.so.3").exists() for lib in ("lib", "lib64", "lib/x86_64-linux-gnu")
        ):
            return p
    return None


def _libdir(prefix: Path) -> Path:
    return next(prefix / d for d in ("lib", "lib64", "lib/x86_64-linux-gnu") if (prefix / d / "libdnnl.so.3").exists())


def _cache_dir() -> Path:
    return _native.cache_dir()


def _build(prefix: Path) -> Path:
    """Compile the custom calls (once per source, compiler command and jaxlib) and return the
    shared library's path; a cached library is checked against its build's size and SHA-256
    first and rebuilt, with a warning, where it is damaged (:mod:`sand_jax._native`)."""
    cxx = _native.compiler(_SOURCE.name, OneDNNUnavailable)
    libdir = _libdir(prefix)
    command = [
        cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-w",
        f"-I{jax.ffi.include_dir()}", f"-I{prefix / 'include'}", str(_SOURCE),
        f"-L{libdir}", "-l:libdnnl.so.3", f"-Wl,-rpath,{libdir}",
    ]
    return _native.build("libsand_onednn", _SOURCE, command, what="sand_jax.nn.onednn", error=OneDNNUnavailable)


@functools.cache
def _library() -> ctypes.CDLL:
    """The loaded custom calls, registered with XLA for the CPU platform (once per process)."""
    prefix = _onednn_prefix()
    if prefix is None:
        raise OneDNNUnavailable(
            "oneDNN is not installed (pip install onednn-cpu-gomp==2023.2.0 onednn-devel-cpu-gomp==2023.2.0)"
        )
    lib = ctypes.CDLL(str(_build(prefix)))
    for key, target in _TARGETS.items():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, _SYMBOLS[key])), platform="cpu")
    return lib


def bf16_isa(isa: int) -> bool:
    """Whether oneDNN 3.2 has bfloat16 convolutions on the instruction set ``isa`` (a
    ``dnnl_cpu_isa_t`` bit mask): AVX-512 (``avx512_core`` and above, natively with
    AVX512-BF16 or AMX) or AVX2-VNNI-2. On plain AVX2 (e.g. AMD Zen 2) it creates no bfloat16
    convolution primitive at all."""
    return (isa & 0x27) == 0x27 or isa == 0x1F


@functools.cache
def build_problem() -> str | None:
    """None if the custom calls build and load here, else the reason (one line)."""
    try:
        _library()
    except OneDNNUnavailable as e:
        return str(e)
    except OSError as e:  # the library or one of its dependencies does not load
        return f"loading the oneDNN custom calls failed: {e}"
    return None


@functools.cache
def unavailable() -> str | None:
    """None if the oneDNN bfloat16 convolutions can be used in this process, else the reason
    (one line): the custom calls do not build or load, or the CPU's instruction set has no
    bfloat16 convolutions in oneDNN."""
    problem = build_problem()
    if problem is not None:
        return problem
    isa = _library().sand_onednn_effective_isa()
    if not bf16_isa(isa):
        return (f"this CPU's instruction set ({_ISA_NAMES.get(isa, hex(isa))}) has no bfloat16 "
                "convolutions in oneDNN 3.2 (they need AVX-512 or AVX2-VNNI-2)")
    return None


def info() -> dict[str, str]:
    """oneDNN's version and the instruction set it dispatches to here (for reports)."""
    lib = _library()
    v = lib.sand_onednn_version()
    isa = lib.sand_onednn_effective_isa()
    return {"version": f"{v // 10000}.{v // 100 % 100}.{v % 100}", "isa": _ISA_NAMES.get(isa, hex(isa))}


# How oneDNN sees the activations of each of the three convolutions (forward, input
# gradient, weight gradient): ``n``, XLA's NHWC buffers in place, or ``b``, oneDNN's own
# channel-blocked layout (nChw8c on AVX2, nChw16c on AVX-512) reached by a reorder in and
# out of the call, as PyTorch feeds it. Measured on AVX2 (oneDNN 3.2, a float32 gradient of
# the SAND branch at 256x512, docs/performance.md): the weight gradient on nhwc takes 2.2x as
# long as on the blocked layout, far more than its two reorders; the forward and the input
# gradient run as fast in place, so reorders would only add to them.
LAYOUTS = {"nhwc": "nnn", "blocked": "bbb", "blocked-weights": "nnb"}


def default_layout(dtype) -> str:
    """The activation layouts (a :data:`LAYOUTS` name) of :func:`conv2d` for a compute dtype:
    ``blocked-weights`` for float32, ``nhwc`` for bfloat16 (measured fast in place on
    AVX-512 / AMX, where its gradients were built and timed)."""
    return "blocked-weights" if jnp.dtype(dtype) == jnp.float32 else "nhwc"


def _attrs(stride: int, dilation: int, padding, layout: str) -> dict[str, np.int64]:
    (pt, pb), (pl, pr) = padding
    vals = dict(stride_h=stride, stride_w=stride, dilation_h=dilation, dilation_w=dilation,
                pad_top=pt, pad_bottom=pb, pad_left=pl, pad_right=pr, blocked=int(layout == "b"))
    return {k: np.int64(v) for k, v in vals.items()}


def _out_hw(h: int, w: int, k: int, stride: int, dilation: int, padding) -> tuple[int, int]:
    (pt, pb), (pl, pr) = padding
    span = dilation * (k - 1) + 1
    return (h + pt + pb - span) // stride + 1, (w + pl + pr - span) // stride + 1


def _call(kind: str, out: jax.ShapeDtypeStruct, a, b, stride, dilation, padding, layouts: str):
    """One custom call; ``layouts`` is a :data:`LAYOUTS` value, one letter per kind in the
    order of ``_TARGETS`` (forward, input gradient, weight gradient)."""
    _library()
    layout = layouts[list(_TARGETS).index(kind)]
    return jax.ffi.ffi_call(_TARGETS[kind], out, vmap_method="sequential")(
        a, b, **_attrs(stride, dilation, padding, layout))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6))
def _conv(x, w, stride, dilation, padding, out_dtype, layouts):
    n, h, wd, _ = x.shape
    ho, wo = _out_hw(h, wd, w.shape[0], stride, dilation, padding)
    out = jax.ShapeDtypeStruct((n, ho, wo, w.shape[3]), out_dtype)
    # The float32 kernel goes in as it is: oneDNN's reorder into its blocked layout rounds it
    # to x's dtype (one pass instead of an XLA convert per call).
    return _call("fwd", out, x, w, stride, dilation, padding, layouts)


def _conv_fwd(x, w, stride, dilation, padding, out_dtype, layouts):
    return _conv(x, w, stride, dilation, padding, out_dtype, layouts), (x, w)


def _conv_bwd(stride, dilation, padding, out_dtype, layouts, res, g):
    x, w = res
    g = g.astype(x.dtype)
    dx = _call("bwd_data", jax.ShapeDtypeStruct(x.shape, x.dtype), g, w, stride, dilation, padding, layouts)
    # The weight gradient in float32 (oneDNN accumulates in float32), then w's own dtype.
    dw = _call("bwd_weights", jax.ShapeDtypeStruct(w.shape, jnp.float32), x, g, stride, dilation, padding, layouts)
    return dx, dw.astype(w.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv2d(x: jax.Array, w: jax.Array, stride: int = 1, dilation: int = 1, padding=None,
           out_dtype=None, layout: str | None = None) -> jax.Array:
    """NHWC ``x`` (B, H, W, Ci) * HWIO ``w`` (k, k, Ci, Co) through oneDNN.

    ``w`` may be float32 with a bfloat16 ``x`` (it is rounded to ``x``'s dtype inside; its
    gradient is float32); ``padding`` is ``((top, bottom), (left, right))``, default
    PyTorch's ``dilation * (k - 1) // 2``. Returns (B, Ho, Wo, Co) in ``out_dtype`` (default
    ``x``'s; float32 keeps the float32 accumulator unrounded). The input gradient is in
    ``x``'s dtype, the kernel gradient float32 then ``w``'s. ``layout`` names a
    :data:`LAYOUTS` policy (how oneDNN reads the activations of each of the three
    convolutions; default :func:`default_layout` of ``x``'s dtype): the results are the same
    up to accumulation order, only the speed differs. CPU only: raises
    :class:`OneDNNUnavailable` (with the reason) where the custom calls cannot be built.
    """
    if x.ndim != 4 or w.ndim != 4 or w.shape[2] != x.shape[3] or w.shape[0] != w.shape[1]:
        raise ValueError(f"onednn.conv2d: need x (B, H, W, Ci) and w (k, k, Ci, Co); got {x.shape} and {w.shape}")
    if jnp.dtype(x.dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16)):
        raise ValueError(f"onednn.conv2d: x must be float32 or bfloat16, got {jnp.dtype(x.dtype).name}")
    if padding is None:
        p = dilation * (w.shape[0] - 1) // 2
        padding = ((p, p), (p, p))
    padding = tuple(tuple(int(v) for v in pair) for pair in padding)
    out_dtype = jnp.dtype(out_dtype or x.dtype)
    if out_dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16)):
        raise ValueError(f"onednn.conv2d: out_dtype must be float32 or bfloat16, got {out_dtype.name}")
    layout = layout or default_layout(x.dtype)
    if layout not in LAYOUTS:
        raise ValueError(f"onednn.conv2d: layout must be one of {tuple(LAYOUTS)}, got {layout!r}")
    return _conv(x, w, int(stride), int(dilation), padding, out_dtype.name, LAYOUTS[layout])
