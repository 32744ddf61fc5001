"""Semi-global matching compiled for CPUs: the path recursion as an XLA FFI custom call, and
the rest of :func:`sand_jax.sgm.match` as C functions (``sand_jax/csrc/sgm.cc``): the cost
(normalisation and dot products), its contrast and input check, the left-right labels and
interpolation, subpixel enhancement, the "bilateral" filter; each computes what the NumPy code
in :mod:`sand_jax.sgm` does (equal, or within float32 rounding where its docstring says so).

Why: XLA runs :mod:`sand_jax.sgm`'s ``lax.scan`` recursion one row or column at a time with
no vectorisation across the disparities it could use, about 9 ns per voxel and path on a 2-core
CPU (9-11x OpenCV's StereoSGBM at KITTI size). The kernel here is the same recursion, the same
float32 operations per path, over AVX2 vectors of disparities, with the downward and upward
paths on two threads (the source's header says how). It is built like the oneDNN
convolutions (:mod:`sand_jax.nn.onednn`): compiled with ``$CXX`` (else ``g++``) on first use
into the validated cache of :mod:`sand_jax._native`, loaded with ctypes, registered with
``jax.ffi``. :func:`build_problem` says why it cannot be used (no compiler, a failed build);
:mod:`sand_jax.sgm` then keeps its ``lax.scan`` path, which is also what GPUs run
(``lax.platform_dependent``).

Results: float32 costs give float32 path costs, the scan path's operations in the same order
per path; the paths are summed in another order (the down sweep's paths, then the up sweep's),
so the two differ by float32 rounding of the sum (the tests bound it against float64). Integer
costs (int16 / int32 path costs, :func:`integer_plan`) and integer-valued float32 costs with
integer penalties below :data:`FLOAT_EXACT` are exact: equal to the float64 recursion.
"""

from __future__ import annotations

import ctypes
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import _native

__all__ = [
    "FLOAT_EXACT",
    "CENSUS_MAX_RADIUS",
    "KernelUnavailable",
    "bilateral",
    "build_problem",
    "census_bits",
    "check_cost",
    "contrast_gaps",
    "default_threads",
    "dot_cost",
    "integer_big",
    "integer_plan",
    "interpolate",
    "lr_outliers",
    "normalize_groups",
    "paths",
    "right_argmin",
    "subpixel",
]

_SOURCE = Path(__file__).with_name("csrc") / "sgm.cc"
TARGET = "sand_sgm_paths"
# Integer-valued float32 costs and penalties are summed exactly while max |C| + P2 stays below
# this: every path cost then is an integer below 2^21 and every scaled sum a multiple of 1/8.
FLOAT_EXACT = 2**21


class KernelUnavailable(RuntimeError):
    """The SGM kernels cannot be built or loaded here (the message says why)."""


def _isa_flags() -> list[str]:
    """``-mavx2`` where this CPU has AVX2 (the flag is part of the build's name, so a cache
    shared by other machines keeps one build per instruction set)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return []
    return ["-mavx2"] if "avx2" in flags else []


def _build() -> Path:
    cxx = _native.compiler(_SOURCE.name, KernelUnavailable)
    command = [
        # -ffp-contract=off: no fused multiply-adds, so float32 results are the scan path's
        # operations and the bilateral filter's float64 sums NumPy's, rounding for rounding.
        cxx, "-O3", "-std=c++17", "-shared", "-fPIC", "-w", "-ffp-contract=off", "-fno-strict-aliasing",
        *_isa_flags(), f"-isystem{jax.ffi.include_dir()}", str(_SOURCE), "-pthread",
    ]
    return _native.build("libsand_sgm", _SOURCE, command, what="sand_jax.sgm_cpu", error=KernelUnavailable)


_I64 = ctypes.c_int64
_PTR = ctypes.c_void_p
CENSUS_MAX_RADIUS = 3  # (2r + 1)^2 - 1 bits must fit a uint64 mask: 48 at r = 3
_HUGE_PAGE_MIN_BYTES = 4 << 20  # volumes this large are backed by huge pages where Linux allows


@functools.cache
def _library() -> ctypes.CDLL:
    """The loaded kernels, the custom call registered with XLA for the CPU (once per process)."""
    lib = ctypes.CDLL(str(_build()))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.SandSgmPaths), platform="cpu")
    lib.sand_sgm_check_cost.argtypes = [_PTR, _I64, _I64, ctypes.c_double, ctypes.c_double, _PTR, _I64]
    lib.sand_sgm_bilateral.argtypes = [_PTR, _I64, _I64, _PTR, _I64, ctypes.c_double, _PTR, _I64]
    lib.sand_sgm_dot_cost.argtypes = [_PTR, _PTR, _I64, _I64, _I64, _I64, ctypes.c_double, _PTR, _I64, _PTR, _I64,
                                      _PTR, _PTR, _I64]
    lib.sand_sgm_census_bits.argtypes = [_PTR, _I64, _I64, _I64, _PTR, _I64]
    lib.sand_sgm_normalize_groups.argtypes = [_PTR, _I64, _I64, _PTR, _I64, _PTR, _I64]
    lib.sand_sgm_advise_huge_pages.argtypes = [_PTR, _I64]
    lib.sand_sgm_right_argmin.argtypes = [_PTR, _I64, _I64, _I64, _PTR, _I64]
    lib.sand_sgm_lr_outliers.argtypes = [_PTR, _PTR, _I64, _I64, _I64, _PTR, _I64]
    lib.sand_sgm_interpolate.argtypes = [_PTR, _PTR, _I64, _I64, _PTR, _PTR, _I64]
    lib.sand_sgm_subpixel.argtypes = [_PTR, _PTR, _I64, _I64, _PTR, _I64]
    lib.sand_sgm_contrast_gaps.argtypes = [_PTR, _I64, _I64, _I64, _I64, _PTR, _I64]
    return lib


@functools.cache
def build_problem() -> str | None:
    """None if the kernels build and load here, else the reason (one line)."""
    try:
        _library()
    except KernelUnavailable as e:
        return str(e)
    except OSError as e:
        return f"loading the SGM kernels failed: {e}"
    return None


def default_threads() -> int:
    """The CPUs this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------------------ the paths


def integer_big(dtype, penalties: np.ndarray, n_paths: int) -> int:
    """The path cost the kernel gives an impossible disparity on ``dtype`` path costs, for the
    penalty table ``penalties`` (the rounded P1, P1 / slant and P2 of the three classes): the
    largest value with ``2 big + max P`` inside ``dtype`` and ``n_paths big`` inside int32
    (the kernel's ``MakePenalties``)."""
    top = int(np.iinfo(dtype).max)
    return min((top - int(np.max(penalties))) // 2, int(np.iinfo(np.int32).max) // n_paths)


def penalty_table(p: np.ndarray) -> np.ndarray:
    """``(3, 3)`` float32: P1, P1 / slant and P2 (rows) of the penalty classes low, mid, high
    (columns), with the float32 operations of the kernel and of ``sgm._penalties``."""
    p = np.asarray(p, np.float32)
    div = np.array([np.float32(1.0), p[3], p[3] * p[4]], np.float32)
    a = p[0] / div
    return np.stack([a, a / p[5], p[1] / div]).astype(np.float32)


def integer_plan(cost_max: int, p: np.ndarray, n_paths: int, *, adaptive: bool):
    """The path-cost dtype (int16 or int32) that computes SGM on non-negative integer costs
    at most ``cost_max`` exactly, or None (the penalties the pixels can meet are not integers,
    or no integer type holds the path costs: the costs then run as float32).

    Every path cost of a possible disparity lies in ``[0, cost_max + P2]`` and every
    intermediate below ``2 big + P1``; the impossible disparities' ``big`` must exceed
    ``cost_max + 2 P2`` so that it never wins a minimum.
    """
    table = penalty_table(p)
    used = table if adaptive else table[:, :1]  # without images every pixel is class low
    if not np.all(np.isfinite(used)) or not np.all(used == np.rint(used)):
        return None
    rounded = np.rint(np.where(np.isfinite(table), table, 0.0))
    p2 = float(np.max(rounded[2] if adaptive else rounded[2, :1]))
    for dtype in (np.int16, np.int32):
        if cost_max + 2 * p2 < integer_big(dtype, rounded, n_paths):
            return np.dtype(dtype)
    return None


def paths(cost, gl, gr, p, *, directions, sign: int, shear: bool, threads: int):
    """The custom call: ``cost (H, W, D)`` float32 (+inf: impossible) or int16 / int32 (the
    dtype's maximum: impossible), gradients ``gl, gr (R, H, W)``, ``p (6,)`` -> the mean of the
    ``R`` path costs ``(H, W, D)`` float32 and its argmin ``(H, W)`` int32. ``shear``: ``cost``
    is a left view's volume and the right view's is read from it (``C_R(y, x, d) =
    C_L(y, x + d, d)``). Integer path costs use the penalties rounded to integers, which is
    exact only where they are integers (:func:`integer_plan` checks that for
    :func:`sand_jax.sgm.aggregate`). CPU only (traced: any platform, but it runs on CPUs)."""
    _library()
    h, w, n = cost.shape
    dirs = np.array([v for dy_dx in directions for v in dy_dx], np.int64)
    out = (jax.ShapeDtypeStruct((h, w, n), jnp.float32), jax.ShapeDtypeStruct((h, w), jnp.int32))
    return jax.ffi.ffi_call(TARGET, out, vmap_method="sequential")(
        cost, gl.astype(jnp.float32), gr.astype(jnp.float32), p.astype(jnp.float32),
        dirs=dirs, sign=np.int64(sign), shear=np.int64(bool(shear)), threads=np.int64(threads))


# ----------------------------------------------------------------------- host-side helpers


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


ALIGN = 64  # bytes: XLA:CPU takes a NumPy array this aligned without copying it (jax.device_put)


def aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised C-contiguous array whose data starts on an :data:`ALIGN`-byte boundary."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(n + ALIGN, np.uint8)
    offset = (-raw.ctypes.data) % ALIGN
    if n >= _HUGE_PAGE_MIN_BYTES and build_problem() is None:  # before the first write
        _library().sand_sgm_advise_huge_pages(raw.ctypes.data, raw.nbytes)
    return raw[offset: offset + n].view(dtype).reshape(shape)


def as_aligned(a: np.ndarray) -> np.ndarray:
    """``a`` itself where it is C-contiguous and aligned, else an aligned copy."""
    if a.flags.c_contiguous and a.ctypes.data % ALIGN == 0:
        return a
    out = aligned_empty(a.shape, a.dtype)
    np.copyto(out, a)
    return out


def to_device(a: np.ndarray) -> jax.Array:
    """A JAX array of ``a`` on the default device; on a CPU the same memory (no copy of a
    229 MiB volume) where ``a`` is aligned (:func:`as_aligned`). ``a`` must not change while
    the result is in use."""
    return jax.device_put(as_aligned(a))


def check_cost(cost: np.ndarray, bound: float, divide_by: float = 1.0) -> tuple[bool, int, bool]:
    """One pass over a C-contiguous float32 ``(H, W, D)`` volume: (whether a value is NaN or
    -inf, the number of pixels without a finite cost, whether a finite ``|C|`` exceeds
    ``bound``). With ``divide_by != 1`` the volume is first divided by it in place (float32, as
    ``cost /= np.float32(divide_by)``), in the same pass."""
    out = np.zeros(3, np.int64)
    h, w, n = cost.shape
    if divide_by != 1.0 and not (cost.flags.c_contiguous and cost.flags.writeable and cost.dtype == np.float32):
        raise ValueError("check_cost: divide_by needs a writeable C-contiguous float32 volume")
    _library().sand_sgm_check_cost(_ptr(cost), h * w, n, float(bound), float(np.float32(divide_by)), _ptr(out),
                                   default_threads())
    return bool(out[0]), int(out[1]), bool(out[2])


def bilateral(disparity: np.ndarray, kernel: np.ndarray, threshold: float) -> np.ndarray:
    """``sgm.bilateral_filter``'s sums in C, in float32 (its NumPy loop's order, within float32
    rounding of its float64 sums): ``disparity`` ``(H, W)``, ``kernel`` ``(2r + 1, 2r + 1)``
    spatial weights -> float32."""
    d = np.ascontiguousarray(disparity, np.float32)
    k = np.ascontiguousarray(kernel, np.float32)
    h, w = d.shape
    out = np.empty((h, w), np.float32)
    _library().sand_sgm_bilateral(_ptr(d), h, w, _ptr(k), k.shape[0] // 2, float(threshold), _ptr(out),
                                  default_threads())
    return out


def lr_outliers(disp_left: np.ndarray, disp_right: np.ndarray, n_disp: int) -> np.ndarray:
    """``sgm.lr_outliers`` of integer disparities in ``[0, n_disp)`` (the caller checks the
    range): two ``(H, W)`` maps -> ``(H, W)`` uint8 labels."""
    dl = np.ascontiguousarray(disp_left, np.int32)
    dr = np.ascontiguousarray(disp_right, np.int32)
    h, w = dl.shape
    out = np.empty((h, w), np.uint8)
    _library().sand_sgm_lr_outliers(_ptr(dl), _ptr(dr), h, w, int(n_disp), _ptr(out), default_threads())
    return out


def interpolate(disparity: np.ndarray, labels: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """``sgm.interpolate_outliers`` of a finite ``(H, W)`` map with its labels and the 16
    ``(dx, dy)`` walk directions -> float32 ``(H, W)``."""
    d = np.ascontiguousarray(disparity, np.float32)
    o = np.ascontiguousarray(labels, np.uint8)
    dirs = np.ascontiguousarray(directions, np.float64)
    h, w = d.shape
    out = np.empty((h, w), np.float32)
    _library().sand_sgm_interpolate(_ptr(d), _ptr(o), h, w, _ptr(dirs), _ptr(out), default_threads())
    return out


def subpixel(disparity: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """``sgm.subpixel`` of integer disparities in ``[0, D)`` (the caller checks the range) on a
    ``(H, W, D)`` cost, in float64 as the NumPy function computes it -> float32 ``(H, W)``."""
    di = np.ascontiguousarray(disparity, np.int32)
    c = np.ascontiguousarray(cost, np.float32)
    h, w, nd = c.shape
    out = np.empty((h, w), np.float32)
    _library().sand_sgm_subpixel(_ptr(di), _ptr(c), h * w, nd, _ptr(out), default_threads())
    return out


def contrast_gaps(cost: np.ndarray, stride: int) -> np.ndarray:
    """Per pixel of every ``stride``-th row and column of a float32 ``(H, W, D)`` cost, the
    gap ``sgm.cost_contrast`` takes the median of (the finite costs' median minus their
    minimum, float64), NaN where fewer than two costs are finite: ``(ceil(H / s), ceil(W / s))``."""
    c = np.ascontiguousarray(cost, np.float32)
    h, w, nd = c.shape
    s = int(stride)
    out = np.empty((-(-h // s), -(-w // s)), np.float64)
    _library().sand_sgm_contrast_gaps(_ptr(c), h, w, nd, s, _ptr(out), default_threads())
    return out


def right_argmin(vol: np.ndarray) -> np.ndarray:
    """``(H, W)`` int32: the right view's disparities of a left ``(H, W, D)`` float32 volume,
    ``argmin_d vol[y, x' + d, d]`` over ``x' + d < W`` (first minimum), as ``np.argmin`` of
    :func:`sand_jax.stereo.right_view_cost` without building that volume."""
    v = np.ascontiguousarray(vol, np.float32)
    h, w, nd = v.shape
    out = np.empty((h, w), np.int32)
    _library().sand_sgm_right_argmin(_ptr(v), h, w, nd, _ptr(out), default_threads())
    return out


def normalize_groups(f: np.ndarray, group_sizes: tuple[int, ...]) -> np.ndarray:
    """``(..., C)`` float32 with every channel group scaled to unit length, as
    :func:`sand_jax.normalize_groups` (to float32 rounding: the sums run in another order),
    in C: the eager JAX function takes 0.1 s on a KITTI-size map, this a few ms."""
    a = np.ascontiguousarray(f, np.float32)
    sizes = np.ascontiguousarray(group_sizes, np.int64)
    out = aligned_empty(a.shape, np.float32)  # huge pages: a fresh 60 MiB map faults less
    c = a.shape[-1]
    _library().sand_sgm_normalize_groups(_ptr(a), a.size // max(c, 1), c, _ptr(sizes), len(sizes), _ptr(out),
                                         default_threads())
    return out


def dot_cost(f1: np.ndarray, f2: np.ndarray, n_disp: int, groups: int,
             group_sizes: tuple[int, ...] | None = None,
             census: tuple[np.ndarray, np.ndarray, int] | None = None) -> np.ndarray:
    """``-(f1(y, x) . f2(y, x - d)) / groups`` ``(H, W, D)`` float32 (+inf where ``x - d < 0``)
    of two ``(H, W, C)`` float32 feature maps, summed channel by channel in float32. With
    ``group_sizes`` the maps are raw and every descriptor is first group-normalised as
    :func:`normalize_groups` does it (the same values, without normalised copies of the maps).
    With ``census = (bits1, bits2, n)`` (:func:`census_bits` of both images) the census is one
    more group: its cosine ``(n - 2 Hamming) / n`` joins each sum before the division by
    ``groups`` (which counts it); ``C`` may then be 0 (the census alone)."""
    a = np.ascontiguousarray(f1, np.float32)
    b = np.ascontiguousarray(f2, np.float32)
    h, w, c = a.shape
    sizes = None if group_sizes is None else np.ascontiguousarray(group_sizes, np.int64)
    out = aligned_empty((h, w, n_disp), np.float32)
    bits1 = bits2 = None
    if census is not None:
        bits1, bits2 = (np.ascontiguousarray(x, np.uint64) for x in census[:2])
        if bits1.shape != (h, w) or bits2.shape != (h, w):
            raise ValueError(f"dot_cost: census masks {bits1.shape} and {bits2.shape} must be the maps' {(h, w)}")
    _library().sand_sgm_dot_cost(_ptr(a), _ptr(b), h, w, c, n_disp, float(groups), out.ctypes.data,
                                 default_threads(), None if sizes is None else _ptr(sizes),
                                 0 if sizes is None else len(sizes),
                                 None if bits1 is None else _ptr(bits1), None if bits2 is None else _ptr(bits2),
                                 0 if census is None else int(census[2]))
    return out


def census_bits(gray: np.ndarray, radius: int) -> np.ndarray:
    """``sgm.census_features`` of a standardised grey ``(H, W)`` image as ``(H, W)`` uint64 bit
    masks (bit ``k`` set where that channel is +1), ``radius`` 1..:data:`CENSUS_MAX_RADIUS`."""
    g = np.ascontiguousarray(gray, np.float32)
    if not 1 <= int(radius) <= CENSUS_MAX_RADIUS:
        raise ValueError(f"census_bits: radius must be in 1..{CENSUS_MAX_RADIUS} (48 bits), got {radius}")
    h, w = g.shape
    out = np.empty((h, w), np.uint64)
    _library().sand_sgm_census_bits(_ptr(g), h, w, int(radius), _ptr(out), default_threads())
    return out
