"""SAND's own keypoints: corners of the dense descriptor map, with no second network.

A keypoint is worth describing where its descriptor pins the point down: where moving away
from it in *any* direction changes the descriptor. For a shift ``u`` of a window ``w`` around
pixel ``p``, the change ``E(u) = sum_q w(q - p) ||d(q + u) - d(q)||^2`` is, to second order,
``u^T M(p) u`` with the descriptor-space structure tensor

    M = sum_q w(q - p) sum_c grad d_c(q) grad d_c(q)^T        (2 x 2, summed over channels)

(Shi and Tomasi, "Good Features to Track", CVPR 1994, on the ``D`` channels of the map instead
of the grey levels). Its smaller eigenvalue is the change in the *worst* direction: large at
a corner of the descriptor map, near zero along an edge of it (where one direction leaves the
descriptor unchanged) and in flat regions. :func:`distinctiveness` is that eigenvalue;
:func:`detect_sand` keeps its local maxima (non-maximum suppression in a square window), away
from the border, strongest first, refined to sub-pixel positions by a parabola through the
score's neighbours on each axis.

Conventions: points are ``(x, y)``, x right, y down, pixel centres at integers (those of
:func:`sand_jax.sample` and :func:`sand_jax.matching.describe`). Gradients are central
differences with the border pixel replicated; the window is a Gaussian of standard deviation
``sigma`` truncated at ``ceil(3 sigma)`` px, also with the border replicated (OpenCV's
``GaussianBlur`` with ``BORDER_REPLICATE``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["DEFAULT_BORDER", "DEFAULT_NMS_RADIUS", "DEFAULT_SIGMA", "MAX_KEYPOINTS", "detect_sand", "distinctiveness"]

DEFAULT_SIGMA = 1.5  # px: the structure tensor's window (about Shi-Tomasi's 3x3 block, smoothed)
DEFAULT_NMS_RADIUS = 4  # px: no two keypoints closer than this on both axes
DEFAULT_BORDER = 8  # px: keypoints this close to the border are not kept
MAX_KEYPOINTS = 1_000_000  # the budget's bound (sand_jax.matching.MAX_DETECT)


def _check_dense(dense) -> np.ndarray:
    dense = np.asarray(dense)
    if dense.ndim != 3 or min(dense.shape) < 1:
        raise ValueError(f"detect_sand: dense must be (H, W, D) with H, W, D >= 1, got shape {dense.shape}")
    if not np.issubdtype(dense.dtype, np.floating):
        raise ValueError(f"detect_sand: dense must be a float map, got dtype {dense.dtype}")
    dense = dense.astype(np.float32, copy=False)
    if not np.all(np.isfinite(dense)):
        raise ValueError("detect_sand: dense holds non-finite values (NaN or inf)")
    return dense


def _gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    radius = max(1, math.ceil(3.0 * sigma))
    k = 2 * radius + 1
    return cv2.GaussianBlur(image, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)


def distinctiveness(dense, *, sigma: float = DEFAULT_SIGMA) -> np.ndarray:
    """The smaller eigenvalue of the descriptor map's structure tensor at every pixel.

    Args:
      dense: ``(H, W, D)`` float descriptors (e.g. :func:`sand_jax.features`); any array type
        NumPy converts.
      sigma: standard deviation of the Gaussian window, px (> 0).

    Returns:
      ``(H, W)`` float32, >= 0 (up to rounding): the squared descriptor change per squared
      pixel of shift in the direction that changes the descriptor least.

    Raises:
      ValueError: a map that is not ``(H, W, D)`` float, holds NaN or inf, or ``sigma <= 0``.
    """
    dense = _check_dense(dense)
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"detect_sand: sigma must be a positive number of pixels, got {sigma!r}")
    padded = np.pad(dense, ((1, 1), (1, 1), (0, 0)), mode="edge")
    gx = 0.5 * (padded[1:-1, 2:] - padded[1:-1, :-2])
    gy = 0.5 * (padded[2:, 1:-1] - padded[:-2, 1:-1])
    # Summed over channels first: three (H, W) maps, however many channels the model has.
    sxx = _gaussian(np.einsum("hwc,hwc->hw", gx, gx), sigma)
    sxy = _gaussian(np.einsum("hwc,hwc->hw", gx, gy), sigma)
    syy = _gaussian(np.einsum("hwc,hwc->hw", gy, gy), sigma)
    half_trace = 0.5 * (sxx + syy)
    root = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
    return np.maximum(half_trace - root, 0.0).astype(np.float32)


def _check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo or (
        hi is not None and value > hi
    ):
        bound = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"detect_sand: {name} must be an integer {bound}, got {value!r}")
    return int(value)


def detect_sand(
    dense,
    n: int,
    *,
    nms_radius: int = DEFAULT_NMS_RADIUS,
    border: int = DEFAULT_BORDER,
    sigma: float = DEFAULT_SIGMA,
    subpixel: bool = True,
) -> np.ndarray:
    """Keypoints of a dense descriptor map: the strongest local maxima of :func:`distinctiveness`.

    A pixel is a candidate when its score is positive, no pixel within ``nms_radius`` px on
    both axes (a ``(2 r + 1)`` square window, the map's edge clipping it) scores higher
    (equal maxima are all kept), and it lies at least ``border`` px from every edge
    (``border <= x <= W - 1 - border``, the same for y). The ``n`` highest candidates are
    kept, ties in row-major order. With ``subpixel``, each moves by the vertex of the parabola
    through its score and its two neighbours' on each axis (at most half a pixel).

    Args:
      dense: ``(H, W, D)`` float descriptors.
      n: the budget, 1 .. :data:`MAX_KEYPOINTS`; fewer come back when fewer maxima exist.
      nms_radius: suppression radius, px (>= 0; 0: every positive pixel is a candidate).
      border: excluded margin, px (>= 0).
      sigma: the structure tensor's window (:func:`distinctiveness`).
      subpixel: refine the integer maxima.

    Returns:
      ``(N, 2)`` float32 ``(x, y)``, ``N <= n``, strongest first.

    Raises:
      ValueError: a bad map (:func:`distinctiveness`) or option, naming it.
    """
    n = _check_int("n", n, 1, MAX_KEYPOINTS)
    nms_radius = _check_int("nms_radius", nms_radius, 0)
    border = _check_int("border", border, 0)
    score = distinctiveness(dense, sigma=sigma)
    h, w = score.shape
    if nms_radius > 0:
        k = 2 * nms_radius + 1
        # Dilation with a square kernel is the window maximum; its default border value
        # leaves pixels outside the map out of the maximum.
        local_max = cv2.dilate(score, np.ones((k, k), np.uint8))
    else:
        local_max = score
    keep = (score > 0) & (score >= local_max)
    keep[: min(border, h)] = False
    keep[max(h - border, 0):] = False
    keep[:, : min(border, w)] = False
    keep[:, max(w - border, 0):] = False
    flat = np.flatnonzero(keep)
    order = np.argsort(-score.reshape(-1)[flat], kind="stable")[:n]
    ys, xs = np.divmod(flat[order], w)
    points = np.stack([xs, ys], axis=1).astype(np.float32)
    if subpixel and points.shape[0]:
        points += _parabola_offsets(score, xs, ys)
    return points


def _parabola_offsets(score: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """``(N, 2)`` vertex offsets of the parabola through ``score`` at ``x - 1, x, x + 1`` (and
    the same in y), clipped to half a pixel; 0 on an axis without two neighbours or curvature."""
    h, w = score.shape
    out = np.zeros((xs.shape[0], 2), np.float32)
    for axis, (pos, size) in enumerate(((xs, w), (ys, h))):
        inside = (pos >= 1) & (pos <= size - 2)
        lo, hi = np.clip(pos - 1, 0, size - 1), np.clip(pos + 1, 0, size - 1)
        if axis == 0:
            a, b, c = score[ys, lo], score[ys, xs], score[ys, hi]
        else:
            a, b, c = score[lo, xs], score[ys, xs], score[hi, xs]
        a, b, c = (v.astype(np.float64) for v in (a, b, c))
        curvature = a - 2.0 * b + c
        ok = inside & (curvature < 0)
        delta = np.where(ok, 0.5 * (a - c) / np.where(ok, curvature, 1.0), 0.0)
        out[:, axis] = np.clip(delta, -0.5, 0.5)
    return out
