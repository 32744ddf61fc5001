"""Semi-global matching on a matching-cost volume, with MC-CNN's refinement pipeline.

Semi-global matching (Hirschmueller, PAMI 2008) regularises a cost volume ``C (H, W, D)`` (the
matching cost of left pixel ``p = (y, x)`` at disparity ``d``, the match being right pixel
``(y, x - d)``) along straight paths. For each direction ``r = (dy, dx)``, every pixel's path
cost is

    L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d - 1) + P1, L_r(p - r, d + 1) + P1,
                              min_k L_r(p - r, k) + P2) - min_k L_r(p - r, k)

(``L_r(p, d) = C(p, d)`` where ``p - r`` is outside the image: the path starts there), over 4
directions (right, left, down, up; MC-CNN's choice) or 8 (and the diagonals). On CPUs the
recursion runs in a compiled kernel (:mod:`sand_jax.sgm_cpu`: an XLA custom call over vectors of
disparities); on GPUs, and where no C++ compiler builds the kernel, each direction is one
:func:`jax.lax.scan` along rows or columns, all of them in one jitted function. The
aggregated cost is the *mean* of the path costs (MC-CNN divides their sum by 4; the mean keeps
the volume on the scale of ``C``, which matters for the refinement steps after it) and the
disparity its argmin.

**Penalties adapted to the image** (MC-CNN's rule, ``adcensus.cu: sgm2``; chosen over
Hirschmueller's ``P2 = P2' / |I(p) - I(p - r)|``, whose scale depends on the image's intensity
range): with ``D1 = |I_L(p) - I_L(p - r)|`` in the reference image and
``D2 = |I_R(p - d) - I_R(p - d - r)|`` at the match in the other image (intensities are
standardised grey, mean 0 and std 1 per image, as MC-CNN feeds its network; ``D2 = 10`` where
the match or its predecessor falls outside the image),

    (P1, P2) = (pi1, pi2)                  if D1 < tau and D2 < tau
               (pi1, pi2) / (q1 * q2)      if D1 > tau and D2 > tau
               (pi1, pi2) / q1             otherwise,

so that disparity changes are cheap across intensity edges. On paths going down (``dy = +1``)
the step ``d - 1 -> d`` costs ``P1 / V``, on paths going up the step ``d + 1 -> d`` (MC-CNN's
``alpha1``: disparity growing towards the bottom of the image, as on a ground plane or a floor).
Without images the penalties are the constants ``(pi1, pi2)``.

**The cost from SAND features** (:func:`sand_cost`): the descriptor groups are scaled to unit
length (:func:`sand_jax.normalize_groups`) and ``C(p, d) = -(1/G) sum_g <F1_g(p), F2_g(p - d)>``,
the negative mean cosine over the ``G`` groups, in ``[-1, 1]`` whatever the network. For one
group it is exactly MC-CNN-fst's cost (the negative dot product of normalised features), the
cost MC-CNN's published penalties were chosen for. It is computed from the WTA distance volume
(:func:`sand_jax.stereo.cost_volume`): ``-cos = ||F1 - F2||^2 / 2 - 1`` per group. Disparities
without a candidate (``x - d < 0``) cost ``+inf`` and never win; SGM is exact with them as long as
every pixel has one finite cost (``d = 0`` always has).

**The cost divided by its contrast** (:func:`cost_contrast`, ``SGMParams.normalize_cost``; ours):
normalised features fix the cost's *range*, not its *contrast*. A random network's normalised
features of nearby pixels have cosines above 0.99, so the typical gap between a pixel's best
and median cost is about 0.003 (measured on held-out rendered pairs), and MC-CNN's penalties
(2.3, 24.3), a thousand times that, flatten everything. :func:`match`
divides the volume by the median gap, so that the penalties are in units of the cost's own
contrast, whatever the network.

**MC-CNN's refinement** (Zbontar and LeCun, JMLR 2016, section 3.3; as in their ``main.lua`` and
``adcensus.cu``), every step an option of :class:`SGMParams`:

1. cross-based cost aggregation (:func:`cross_arms`, :func:`cbca`; Zhang et al. 2009) before and
   after SGM;
2. SGM (:func:`aggregate`);
3. the left-right consistency check (:func:`lr_outliers`) against the right view's own SGM
   disparity, with MC-CNN's interpolation (:func:`interpolate_outliers`): an occluded pixel
   takes the nearest reliable disparity to its left (the background), a mismatched pixel the
   median of the nearest reliable or occlusion-filled pixels in 16 directions;
4. subpixel enhancement (:func:`subpixel`): the vertex of the parabola through the aggregated
   costs at ``d - 1, d, d + 1``;
5. a median filter (:func:`median_filter`, 5 x 5);
6. MC-CNN's "bilateral" filter (:func:`bilateral_filter`): a Gaussian-weighted mean over the
   pixels whose disparity is within a threshold of the centre's.

**The defaults** (:data:`DEFAULT_PARAMS`) are MC-CNN-fst's published Middlebury values (its
``main.lua``, ``mb`` / ``fast``): ``pi1 = 2.3``, ``pi2 = 24.3`` (``adcensus.cu``'s ``sgm2`` uses
``pi2`` itself as ``P2``), ``tau = 0.08``, ``q1 = 4``, ``q2 = 2``, ``V = 1.5``, no cross-based
aggregation, subpixel enhancement, a 5 x 5 median and the bilateral filter with ``sigma = 6``,
threshold 2, applied to the contrast-normalised cost. MC-CNN runs the left-right check on KITTI
only; here it is on by default (it was better on held-out rendered pairs). A grid on held-out
rendered pairs (``python -m bench.stereo --choose MODEL``, docs/stereo.md) found nothing better
by more than what its pairs resolve; none of the values was tuned on the Middlebury evaluation
pair.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sand_jax import sgm_cpu, stereo
from sand_jax._api import normalize_groups
from sand_jax.losses import GRAY_WEIGHTS

__all__ = [
    "COST_BOUND",
    "COSTS",
    "DEFAULT_PARAMS",
    "DIRECTIONS",
    "PENALTY_BOUND",
    "EDGE_GRADIENT",
    "RIGHT_VIEWS",
    "SGMParams",
    "SGMResult",
    "aggregate",
    "bilateral_filter",
    "cbca",
    "census_features",
    "cost_contrast",
    "cross_arms",
    "interpolate_outliers",
    "lr_outliers",
    "match",
    "median_filter",
    "path_gradient",
    "penalty_problem",
    "right_disparity_from_left",
    "sand_cost",
    "standardized_gray",
    "subpixel",
]

# (dy, dx) of the path direction r; the predecessor of p is p - r.
DIRECTIONS: dict[int, tuple[tuple[int, int], ...]] = {
    4: ((0, 1), (0, -1), (1, 0), (-1, 0)),
    8: ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)),
}
EDGE_GRADIENT = 10.0  # MC-CNN's D2 where the match or its predecessor is outside the image
# Finite costs and penalties beyond these overflow float32 inside the recursion (C + best is up
# to 2 |C| + 2 P2; the mean is summed from path costs scaled by 1 / paths, so it cannot): refused.
COST_BOUND = 1e38
PENALTY_BOUND = 1e37

OUTLIER_MATCH, OUTLIER_OCCLUSION, OUTLIER_MISMATCH = 0, 1, 2


def penalty_problem(p1: float, p2: float) -> str | None:
    """Why ``(p1, p2)`` cannot be SGM's penalties, or None: both in ``[0, PENALTY_BOUND]`` and
    ``p1 <= p2`` (with ``P1 > P2`` a one-level step costs more than any jump, so P1 is never
    used: every disparity change would cost P2)."""
    if not (0 <= p1 <= PENALTY_BOUND and 0 <= p2 <= PENALTY_BOUND):
        return f"p1 and p2 must lie in [0, {PENALTY_BOUND:g}], got p1 {p1:g}, p2 {p2:g}"
    if p1 > p2:
        return (f"p1 must be <= p2 (with P1 > P2 a one-level step costs more than any jump and P1 "
                f"is never used), got p1 {p1:g}, p2 {p2:g}")
    return None


def _levels(name: str, max_disparity) -> int:
    """``max_disparity`` as an int >= 1; a float (2.5, or 2.0) or a bool is refused, as NumPy
    refuses them for a size, instead of being cut to a whole number of levels."""
    if isinstance(max_disparity, (bool, np.bool_)) or not isinstance(max_disparity, (int, np.integer)):
        raise ValueError(f"{name}: max_disparity must be a whole number of levels >= 1, got {max_disparity!r}")
    if max_disparity < 1:
        raise ValueError(f"{name}: max_disparity must be >= 1, got {max_disparity}")
    return int(max_disparity)


RIGHT_VIEWS = ("sgm", "left")  # SGMParams.right_view
COSTS = ("sand", "sand+census", "census")  # SGMParams.cost


@dataclasses.dataclass(frozen=True)
class SGMParams:
    """The stereo pipeline's parameters (module docstring); defaults: MC-CNN-fst, Middlebury.

    Attributes:
      directions: 4 or 8 SGM paths.
      cost: the matching cost: ``'sand'`` (the descriptors' groups), ``'census'`` (the census
        transform of the images, :func:`census_features`, no descriptors) or ``'sand+census'``
        (the census as one more group beside the descriptors': the mean of the groups' and
        the census' cosines, MC-CNN's and AD-census' fusion of a learned and a local cost).
      census_radius: the census window's radius ``r`` (a ``(2r + 1)^2 - 1``-bit transform).
      normalize_cost: divide the cost by its contrast (:func:`cost_contrast`), so that the
        penalties are in units of the typical gap between a pixel's best and median cost.
      p1, p2: the penalties ``pi1``, ``pi2`` (on the cost's scale, ``[-1, 1]`` for
        :func:`sand_cost`).
      tau: intensity-difference threshold of the penalty rule (standardised grey levels);
        ``inf`` keeps the penalties constant.
      q1, q2: the penalty divisors at intensity edges.
      slant: ``V``, the divisor of ``P1`` for disparity growing downwards (1: off).
      cbca_before, cbca_after: iterations of cross-based aggregation before / after SGM.
      cbca_distance, cbca_intensity: the cross arms' length limit ``L1`` and intensity
        threshold ``tau1`` (MC-CNN-acrt's Middlebury values).
      lr_check: the left-right check with MC-CNN's interpolation.
      right_view: where the check's right-view disparities come from: ``'sgm'`` (MC-CNN: the
        right view's own SGM, a second aggregation) or ``'left'`` (StereoSGBM's check: the
        argmin along the left aggregated volume's diagonals, ``argmin_d S_L(x' + d, d)``,
        :func:`right_disparity_from_left`; no second aggregation).
      subpixel: parabola subpixel enhancement.
      median: median filter size (odd; 0 or 1: off).
      blur_sigma, blur_threshold: the bilateral filter (``blur_sigma = 0``: off).
    """

    directions: int = 4
    cost: str = "sand"
    census_radius: int = 2
    normalize_cost: bool = True
    p1: float = 2.3
    p2: float = 24.3
    tau: float = 0.08
    q1: float = 4.0
    q2: float = 2.0
    slant: float = 1.5
    cbca_before: int = 0
    cbca_after: int = 0
    cbca_distance: int = 14
    cbca_intensity: float = 0.02
    lr_check: bool = True
    right_view: str = "sgm"
    subpixel: bool = True
    median: int = 5
    blur_sigma: float = 6.0
    blur_threshold: float = 2.0

    def __post_init__(self):
        if self.directions not in DIRECTIONS:
            raise ValueError(f"SGMParams: directions must be 4 or 8, got {self.directions}")
        for name in ("p1", "p2", "q1", "q2", "slant"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= (1.0 if name in ("q1", "q2", "slant") else 0.0)):
                raise ValueError(f"SGMParams: {name} must be finite and >= "
                                 f"{1 if name in ('q1', 'q2', 'slant') else 0}, got {v}")
        problem = penalty_problem(self.p1, self.p2)
        if problem:
            raise ValueError(f"SGMParams: {problem}")
        if not self.tau > 0:
            raise ValueError(f"SGMParams: tau must be > 0 (inf: constant penalties), got {self.tau}")
        if min(self.cbca_before, self.cbca_after) < 0 or self.cbca_distance < 1 or not self.cbca_intensity > 0:
            raise ValueError("SGMParams: cbca iterations must be >= 0, cbca_distance >= 1 and cbca_intensity > 0")
        if self.cost not in COSTS:
            raise ValueError(f"SGMParams: cost must be one of {', '.join(COSTS)}, got {self.cost!r}")
        if isinstance(self.census_radius, bool) or not isinstance(self.census_radius, int) or self.census_radius < 1:
            raise ValueError(f"SGMParams: census_radius must be an integer >= 1, got {self.census_radius!r}")
        if self.right_view not in RIGHT_VIEWS:
            raise ValueError(f"SGMParams: right_view must be one of {', '.join(RIGHT_VIEWS)}, got {self.right_view!r}")
        if self.median < 0 or (self.median > 1 and self.median % 2 == 0):
            raise ValueError(f"SGMParams: median must be 0, 1 or an odd size, got {self.median}")
        if not (self.blur_sigma >= 0 and math.isfinite(self.blur_sigma) and self.blur_threshold > 0):
            raise ValueError("SGMParams: blur_sigma must be finite and >= 0, blur_threshold > 0")


DEFAULT_PARAMS = SGMParams()


class SGMResult(NamedTuple):
    """The pipeline's output.

    Attributes:
      disparity: ``(H, W)`` float32 left disparity (dense; ``x_right = x_left - disparity``).
      valid: ``(H, W)`` bool, all True (every pixel gets an estimate; kept for the scorers).
      outliers: ``(H, W)`` uint8 left-right labels before interpolation (0 match, 1 occlusion,
        2 mismatch; all 0 without the check).
      raw: ``(H, W)`` int32 argmin of the aggregated left cost, before any refinement.
    """

    disparity: np.ndarray
    valid: np.ndarray
    outliers: np.ndarray
    raw: np.ndarray


# ----------------------------------------------------------------------------------- costs


def sand_cost(
    f1: np.ndarray,
    f2: np.ndarray,
    *,
    max_disparity: int,
    group_sizes: Sequence[int] | None = None,
) -> np.ndarray:
    """The left cost volume of dense descriptors, ``-(1/G) sum_g cos_g`` (module docstring).

    Computed as ``-(1/G) <F1(p), F2(p - d)>`` of the group-normalised features (the sum of the
    groups' cosines is the dot product of the concatenated unit-length groups), in float32: in
    C (:func:`sand_jax.sgm_cpu.dot_cost`) where the kernels build, else with NumPy.

    Args:
      f1, f2: ``(H, W, C)`` left and right features (any scale: each group is normalised).
      max_disparity: ``D``, levels ``0 .. D - 1`` (an integer).
      group_sizes: channels per group (None: one group of ``C``).

    Returns:
      ``(H, W, D)`` float32 in ``[-1, 1]`` (up to rounding), ``+inf`` where ``x - d < 0``.
    """
    n_disp = _levels("sand_cost", max_disparity)
    f1, f2, sizes = _check_features("sand_cost", f1, f2, group_sizes)
    if sgm_cpu.build_problem() is None:
        return sgm_cpu.dot_cost(f1, f2, n_disp, len(sizes), group_sizes=sizes)  # normalised inside
    n1 = np.asarray(normalize_groups(f1, sizes), np.float32)
    n2 = np.asarray(normalize_groups(f2, sizes), np.float32)
    h, w, _ = n1.shape
    cost = np.full((h, w, n_disp), np.inf, np.float32)
    g = np.float32(len(sizes))
    for d in range(min(n_disp, w)):
        cost[:, d:, d] = -(np.einsum("hwc,hwc->hw", n1[:, d:], n2[:, : w - d]) / g)
    return cost


def _check_features(name: str, f1, f2, group_sizes) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Two float32 ``(H, W, C)`` maps of one shape and their groups' channel counts (None: one
    group), or the one-line error naming the caller."""
    f1, f2 = np.asarray(f1, np.float32), np.asarray(f2, np.float32)
    if f1.ndim != 3 or f1.shape != f2.shape:
        raise ValueError(f"{name}: features must be two (H, W, C) maps of one shape, got {f1.shape} and {f2.shape}")
    sizes = tuple(int(s) for s in (group_sizes or (f1.shape[-1],)))
    if sum(sizes) != f1.shape[-1] or min(sizes) < 1:
        raise ValueError(f"{name}: group_sizes {sizes} must be positive and add up to the "
                         f"{f1.shape[-1]} channels of the features")
    return f1, f2, sizes


def census_features(image: np.ndarray, *, radius: int = 2) -> np.ndarray:
    """The census transform of an image as ``+-1`` channels: for each of the ``(2r + 1)^2 - 1``
    neighbours ``q`` of pixel ``p`` (in row-major window order), ``+1`` where
    ``I(q) < I(p)``, else ``-1``, on :func:`standardized_gray` with the border replicated.

    Two such vectors of ``n`` bits at Hamming distance ``h`` have the cosine ``1 - 2 h / n``, so
    as a group of :func:`sand_cost` the census is the Hamming cost (scaled to ``[-1, 1]``) and,
    beside descriptor groups, fuses with them as one more group.

    Args:
      image: ``(H, W[, 3])`` image.
      radius: ``r >= 1``.

    Returns:
      ``(H, W, (2r + 1)^2 - 1)`` float32 of ``+-1``.
    """
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 1:
        raise ValueError(f"census_features: radius must be an integer >= 1, got {radius!r}")
    return _census_of_gray(standardized_gray(image), int(radius))


def _census_of_gray(g: np.ndarray, r: int) -> np.ndarray:
    """:func:`census_features` of an already standardised grey ``(H, W)`` image."""
    h, w = g.shape
    padded = np.pad(g, r, mode="edge")
    out = np.empty((h, w, (2 * r + 1) ** 2 - 1), np.float32)
    k = 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy or dx:
                out[..., k] = np.where(padded[r + dy: r + dy + h, r + dx: r + dx + w] < g, 1.0, -1.0)
                k += 1
    return out


def cost_contrast(cost: np.ndarray, *, stride: int = 4) -> float:
    """The typical contrast of a cost volume: the median over pixels (every ``stride``-th row
    and column) of ``median_d C(p, d) - min_d C(p, d)`` over the finite costs (the median of an
    even count being the mean of the middle two, as ``np.nanmedian``); pixels with fewer than
    two finite costs are skipped; 1 where that is not positive (a constant volume). The
    per-pixel gaps of a float32 volume come from C where the kernels build
    (:func:`sand_jax.sgm_cpu.contrast_gaps`, the same values).

    Args:
      cost: ``(H, W, D)`` costs (``+inf`` for impossible disparities).

    Returns:
      A positive float.
    """
    if np.ndim(cost) != 3:
        raise ValueError(f"cost_contrast: cost must be (H, W, D), got shape {np.shape(cost)}")
    if isinstance(cost, np.ndarray) and cost.dtype == np.float32 and sgm_cpu.build_problem() is None:
        gaps = sgm_cpu.contrast_gaps(cost, stride).ravel()  # in C: a partial sort per pixel
        gaps = gaps[~np.isnan(gaps)]
        if not gaps.size:
            return 1.0
        gap = float(np.median(gaps))
        return gap if gap > 0 else 1.0
    c = np.asarray(cost)[::stride, ::stride]
    # Sorted in the volume's own type (float32: half the time of float64), the order statistics
    # then taken to float64: the same values as sorting float64 copies.
    c = c.reshape(-1, c.shape[-1])
    finite = np.isfinite(c)
    count = finite.sum(axis=1)
    keep = count >= 2
    if not keep.any():
        return 1.0
    # Sorting with every non-finite value last (+inf) gives the finite values' order statistics.
    srt = np.sort(np.where(finite, c, np.inf)[keep], axis=1).astype(np.float64, copy=False)
    k = count[keep]
    rows = np.arange(len(k))
    med = (srt[rows, (k - 1) // 2] + srt[rows, k // 2]) / 2
    gap = float(np.median(med - srt[:, 0]))
    return gap if gap > 0 else 1.0


def standardized_gray(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` or ``(H, W, 3)`` image -> float32 ``(H, W)`` grey (``0.299 R + 0.587 G + 0.114 B``
    for colour), standardised to mean 0 and std 1 (all zeros for a constant image), as MC-CNN
    prepares its inputs."""
    x = np.asarray(image, np.float64)
    if x.ndim == 3 and x.shape[-1] == 3:
        x = x @ np.array(GRAY_WEIGHTS)
    elif x.ndim == 3 and x.shape[-1] == 1:
        x = x[..., 0]
    if x.ndim != 2:
        raise ValueError(f"standardized_gray: image must be (H, W) or (H, W, 1|3), got {np.shape(image)}")
    std = x.std()
    return ((x - x.mean()) / std if std > 0 else np.zeros_like(x)).astype(np.float32)


def path_gradient(gray: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``|I(y, x) - I(y - dy, x - dx)|`` ``(H, W)`` float32 along direction ``(dy, dx)``;
    :data:`EDGE_GRADIENT` where ``(y - dy, x - dx)`` is outside the image."""
    g = np.asarray(gray, np.float32)
    h, w = g.shape
    out = np.full((h, w), EDGE_GRADIENT, np.float32)
    ys = slice(max(dy, 0), h + min(dy, 0))
    xs = slice(max(dx, 0), w + min(dx, 0))
    ps = slice(max(-dy, 0), h + min(-dy, 0))
    px = slice(max(-dx, 0), w + min(-dx, 0))
    out[ys, xs] = np.abs(g[ys, xs] - g[ps, px])
    return out


# ------------------------------------------------------------------------------------ SGM


def _penalties(d1: jax.Array, d2: jax.Array, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """MC-CNN's penalty rule: ``d1 (N, 1)``, ``d2 (N, D)`` -> ``(P1, P2)`` each ``(N, D)``."""
    p1, p2, tau, q1, q2 = p[0], p[1], p[2], p[3], p[4]
    low = (d1 < tau) & (d2 < tau)
    high = (d1 > tau) & (d2 > tau)
    div = jnp.where(low, 1.0, jnp.where(high, q1 * q2, q1))
    return p1 / div, p2 / div


def _step(prev: jax.Array, c: jax.Array, d1: jax.Array, d2: jax.Array, p: jax.Array, dy: int) -> jax.Array:
    """One step of the recursion: ``prev (N, D)`` (the predecessors' path costs; zeros at path
    starts, which gives ``L = C`` there), ``c (N, D)`` -> ``L (N, D)``."""
    p1, p2 = _penalties(d1[:, None], d2, p)
    slant = p[5]
    p1_up = p1 / slant if dy == 1 else p1  # from d - 1 (disparity grows along a downward path)
    p1_down = p1 / slant if dy == -1 else p1  # from d + 1
    fill = jnp.full_like(prev[:, :1], jnp.inf)
    from_lower = jnp.concatenate([fill, prev[:, :-1]], axis=1)  # prev at d - 1
    from_upper = jnp.concatenate([prev[:, 1:], fill], axis=1)  # prev at d + 1
    m = jnp.min(prev, axis=1, keepdims=True)
    best = jnp.minimum(jnp.minimum(prev, m + p2), jnp.minimum(from_lower + p1_up, from_upper + p1_down))
    return c + best - m


def _path(total, cost, gl, gr, p, dy: int, dx: int, sign: int, scale: float):
    """Adds one direction's path costs, times ``scale``, to ``total (H, W, D)``."""
    h, w, n_disp = cost.shape
    ds = jnp.arange(n_disp)
    if dy == 0:  # along rows: scan over the columns, one (H, D) slice per step
        def body(carry, x):
            prev, total = carry
            c = jax.lax.dynamic_index_in_dim(cost, x, 1, keepdims=False)
            d1 = jax.lax.dynamic_index_in_dim(gl, x, 1, keepdims=False)
            idx = x + sign * ds
            ok = (idx >= 0) & (idx < w)
            d2 = jnp.where(ok[None, :], jnp.take(gr, jnp.clip(idx, 0, w - 1), axis=1), EDGE_GRADIENT)
            cur = _step(prev, c, d1, d2, p, 0)
            old = jax.lax.dynamic_index_in_dim(total, x, 1, keepdims=False)
            total = jax.lax.dynamic_update_index_in_dim(total, old + cur * scale, x, 1)
            return (cur, total), None

        init = (jnp.zeros((h, n_disp), cost.dtype), total)
        (_, total), _ = jax.lax.scan(body, init, jnp.arange(w), reverse=dx < 0)
        return total

    xs = jnp.arange(w)
    idx = xs[:, None] + sign * ds[None, :]
    ok = (idx >= 0) & (idx < w)
    idx = jnp.clip(idx, 0, w - 1)
    zero = jnp.zeros((1, n_disp), cost.dtype)

    def body(carry, y):  # along columns or diagonals: scan over the rows, one (W, D) slice per step
        prev, total = carry
        if dx == 1:
            prev = jnp.concatenate([zero, prev[:-1]], axis=0)  # predecessor of x is x - 1
        elif dx == -1:
            prev = jnp.concatenate([prev[1:], zero], axis=0)  # predecessor of x is x + 1
        c = jax.lax.dynamic_index_in_dim(cost, y, 0, keepdims=False)
        d1 = jax.lax.dynamic_index_in_dim(gl, y, 0, keepdims=False)
        row = jax.lax.dynamic_index_in_dim(gr, y, 0, keepdims=False)
        d2 = jnp.where(ok, row[idx], EDGE_GRADIENT)
        cur = _step(prev, c, d1, d2, p, dy)
        old = jax.lax.dynamic_index_in_dim(total, y, 0, keepdims=False)
        total = jax.lax.dynamic_update_index_in_dim(total, old + cur * scale, y, 0)
        return (cur, total), None

    init = (jnp.zeros((w, n_disp), cost.dtype), total)
    (_, total), _ = jax.lax.scan(body, init, jnp.arange(h), reverse=dy < 0)
    return total


def _shear(cost):
    """The right view's volume of a left one, ``C_R(y, x, d) = C_L(y, x + d, d)`` (+inf past
    the right edge): :func:`sand_jax.stereo.right_view_cost` in JAX."""
    _, w, n_disp = cost.shape
    xs = jnp.arange(w)[:, None] + jnp.arange(n_disp)[None, :]
    picked = cost[:, jnp.clip(xs, 0, w - 1), jnp.arange(n_disp)[None, :]]
    return jnp.where((xs < w)[None], picked, jnp.inf)


def _scan_paths(cost, gls, grs, p, *, directions, sign: int, shear: bool):
    """The ``lax.scan`` recursion (GPUs, and CPUs without the kernel): ``(mean, argmin)``.

    Each path's costs are scaled by ``1 / len(directions)`` (4 or 8: exact) before they are
    summed, so that the mean of costs near :data:`COST_BOUND` does not overflow; the sum is
    the same as summing first and dividing."""
    if jnp.issubdtype(cost.dtype, jnp.integer):  # the kernel's integer input: max = impossible
        cost = jnp.where(cost == jnp.iinfo(cost.dtype).max, jnp.inf, cost.astype(jnp.float32))
    if shear:
        cost = _shear(cost)
    p = p.astype(cost.dtype)
    total = jnp.zeros_like(cost)
    scale = 1.0 / len(directions)
    for k, (dy, dx) in enumerate(directions):
        total = _path(total, cost, gls[k].astype(cost.dtype), grs[k].astype(cost.dtype), p, dy, dx, sign, scale)
    return total, jnp.argmin(total, axis=-1).astype(jnp.int32)


def _aggregate_argmin_impl(cost, gls, grs, p, directions: tuple[tuple[int, int], ...], sign: int,
                           shear: bool = False, threads: int | None = None):
    """``cost (H, W, D)``, per-direction gradients ``gls, grs (R, H, W)``, ``p (6,)`` -> the mean
    of the path costs ``(H, W, D)`` and its argmin ``(H, W)`` int32. Penalty values are traced:
    changing them does not recompile. On CPUs the compiled kernel (:mod:`sand_jax.sgm_cpu`)
    where it builds, for float32, int16 and int32 costs; elsewhere (GPUs, float64, no kernel)
    the ``lax.scan`` recursion. ``shear``: ``cost`` is a left volume and the right view's is
    aggregated (``sign`` +1)."""
    scan = functools.partial(_scan_paths, directions=directions, sign=sign, shear=shear)
    if cost.dtype not in (jnp.float32, jnp.int16, jnp.int32) or sgm_cpu.build_problem() is not None:
        return scan(cost, gls, grs, p)
    threads = threads or sgm_cpu.default_threads()
    kernel = functools.partial(sgm_cpu.paths, directions=directions, sign=sign, shear=shear, threads=threads)
    return lax.platform_dependent(cost, gls, grs, p, cpu=kernel, default=scan)


def _aggregate_impl(cost, gls, grs, p, directions: tuple[tuple[int, int], ...], sign: int):
    """:func:`_aggregate_argmin_impl`'s mean alone."""
    return _aggregate_argmin_impl(cost, gls, grs, p, directions, sign)[0]


_aggregate = jax.jit(_aggregate_impl, static_argnames=("directions", "sign"))
_aggregate_argmin = jax.jit(_aggregate_argmin_impl, static_argnames=("directions", "sign", "shear", "threads"))


def _check_cost(name: str, cost: np.ndarray, divide_by: float = 1.0) -> np.ndarray:
    """The volume as the recursion takes it: float32 (from any float type; integers as they
    are), with its one-line errors: not ``(H, W, D)``, NaN or ``-inf``, a pixel without a finite
    (integers: non-maximal) cost, a finite cost beyond :data:`COST_BOUND`. ``divide_by``: a
    float32 volume of the caller's own, divided by it in place first (in the checking pass
    where the kernels build)."""
    if divide_by != 1.0:
        if sgm_cpu.build_problem() is None and isinstance(cost, np.ndarray) and cost.dtype == np.float32 \
                and cost.ndim == 3 and cost.flags.c_contiguous and cost.flags.writeable and min(cost.shape) >= 1:
            _raise_cost_problems(name, *sgm_cpu.check_cost(cost, COST_BOUND, divide_by))
            return cost
        cost /= np.float32(divide_by)
    cost = np.asarray(cost)
    if cost.ndim != 3 or min(cost.shape) < 1:
        raise ValueError(f"{name}: cost must be a non-empty (H, W, D) volume, got shape {cost.shape}")
    if np.issubdtype(cost.dtype, np.integer):
        if not (cost != np.iinfo(cost.dtype).max).any(axis=-1).all():
            raise ValueError(f"{name}: every pixel needs at least one possible cost (integer costs: below "
                             f"{np.iinfo(cost.dtype).max}, the {cost.dtype} maximum, which marks an impossible one)")
        return np.ascontiguousarray(cost)
    if not np.issubdtype(cost.dtype, np.floating):
        raise ValueError(f"{name}: cost must be a float or integer volume, got {cost.dtype}")
    if cost.dtype != np.float32:  # checked before float32 could turn a large value into +inf
        with np.errstate(invalid="ignore"):
            if (np.abs(np.where(np.isfinite(cost), cost, 0)) > COST_BOUND).any():
                raise ValueError(f"{name}: finite costs must lie within +-{COST_BOUND:g} (larger ones overflow "
                                 "float32 path costs); rescale the volume")
    cost = np.ascontiguousarray(cost, np.float32)
    if sgm_cpu.build_problem() is None:
        bad, empty, beyond = sgm_cpu.check_cost(cost, COST_BOUND)
    else:
        lo = cost.min(axis=-1)  # NaN where any NaN, -inf where any -inf, +inf where none is finite
        bad = bool(np.isnan(lo).any() or (lo == -np.inf).any())
        empty = int((lo == np.inf).sum())
        with np.errstate(invalid="ignore"):
            beyond = bool((np.abs(np.where(np.isfinite(cost), cost, 0)) > COST_BOUND).any())
    _raise_cost_problems(name, bad, empty, beyond)
    return cost


def _raise_cost_problems(name: str, bad: bool, empty: int, beyond: bool) -> None:
    if bad:
        raise ValueError(f"{name}: cost holds NaN or -inf (use +inf for impossible disparities)")
    if empty:
        raise ValueError(f"{name}: every pixel needs at least one finite cost ({empty} have none)")
    if beyond:
        raise ValueError(f"{name}: finite costs must lie within +-{COST_BOUND:g} (larger ones overflow float32 "
                         "path costs); rescale the volume")


def _gradients(h: int, w: int, dirs, reference_image, matched_image, name: str):
    """Per-direction gradients ``(R, H, W)`` of both images, or zeros (constant penalties)."""
    if reference_image is None:
        zeros = np.zeros((len(dirs), h, w), np.float32)
        return zeros, zeros
    a, b = standardized_gray(reference_image), standardized_gray(matched_image)
    if a.shape != (h, w) or b.shape != (h, w):
        raise ValueError(f"{name}: images {a.shape} and {b.shape} do not match the cost's {(h, w)}")
    return _gradients_of_gray(dirs, a, b)


def _gradients_of_gray(dirs, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_gradients` of two standardised grey images of the cost's size."""
    return (np.stack([path_gradient(a, dy, dx) for dy, dx in dirs]),
            np.stack([path_gradient(b, dy, dx) for dy, dx in dirs]))


def _as_kernel_input(cost: np.ndarray, p: np.ndarray, n_paths: int, adaptive: bool) -> np.ndarray:
    """Integer costs as the integer kernel takes them (int16 or int32, the type's maximum where
    impossible) where that is exact (:func:`sand_jax.sgm_cpu.integer_plan`), else as float32
    (+inf where impossible); float32 as it is."""
    if not np.issubdtype(cost.dtype, np.integer):
        return cost
    impossible = cost == np.iinfo(cost.dtype).max
    low = int(cost.min())
    high = int(np.max(cost, where=~impossible, initial=0))
    plan = None
    if low >= 0 and sgm_cpu.build_problem() is None:
        plan = sgm_cpu.integer_plan(high, p, n_paths, adaptive=adaptive)
    if plan is None:
        return np.where(impossible, np.float32(np.inf), cost.astype(np.float32))
    out = cost.astype(plan)
    out[impossible] = np.iinfo(plan).max
    return out


def aggregate(
    cost: np.ndarray,
    *,
    p1: float = DEFAULT_PARAMS.p1,
    p2: float = DEFAULT_PARAMS.p2,
    directions: int = DEFAULT_PARAMS.directions,
    reference_image: np.ndarray | None = None,
    matched_image: np.ndarray | None = None,
    tau: float = DEFAULT_PARAMS.tau,
    q1: float = DEFAULT_PARAMS.q1,
    q2: float = DEFAULT_PARAMS.q2,
    slant: float = 1.0,
    view: str = "left",
) -> np.ndarray:
    """Semi-global matching: the mean over ``directions`` paths of ``L_r`` (module docstring).

    On CPUs the recursion runs in the compiled kernel of :mod:`sand_jax.sgm_cpu` (where the
    system's C++ compiler builds it; else, and on GPUs, in ``lax.scan``). Float costs are
    computed in float32. Integer costs (any integer dtype, the dtype's maximum marking an
    impossible disparity) are computed exactly in int16 or int32 where they are non-negative,
    the penalties the pixels meet are integers and the path costs fit; otherwise in float32.

    Args:
      cost: ``(H, W, D)`` matching costs, ``+inf`` for impossible disparities (at least one
        finite cost per pixel, no NaN, finite ones within :data:`COST_BOUND`).
      p1, p2: penalties ``pi1 <= pi2``, each in ``[0, PENALTY_BOUND]``.
      directions: 4 (horizontal and vertical) or 8 (and the diagonals).
      reference_image, matched_image: ``(H, W[, 3])`` images of the volume's own view and of
        the other view, for the adaptive penalties (both or neither; standardised here with
        :func:`standardized_gray`). Without them the penalties are constant.
      tau, q1, q2: MC-CNN's penalty rule (ignored without images).
      slant: ``V``, the divisor of ``P1`` for disparity growing downwards (1: off).
      view: ``'left'`` (the match of ``x`` at ``d`` is ``x - d`` in the other image) or
        ``'right'`` (``x + d``, a right-view volume as :func:`sand_jax.stereo.right_view_cost`).

    Returns:
      ``(H, W, D)`` float32 aggregated costs (``+inf`` where ``cost`` is).
    """
    cost = _check_cost("aggregate", cost)
    if directions not in DIRECTIONS:
        raise ValueError(f"aggregate: directions must be 4 or 8, got {directions}")
    if view not in ("left", "right"):
        raise ValueError(f"aggregate: view must be 'left' or 'right', got {view!r}")
    if (reference_image is None) != (matched_image is None):
        raise ValueError("aggregate: give both reference_image and matched_image, or neither")
    if not (all(math.isfinite(v) for v in (p1, p2, q1, q2, slant)) and p1 >= 0 and p2 >= 0
            and min(q1, q2, slant) >= 1):
        raise ValueError(f"aggregate: need finite p1, p2 >= 0 and q1, q2, slant >= 1, "
                         f"got {p1}, {p2}, {q1}, {q2}, {slant}")
    problem = penalty_problem(p1, p2)
    if problem:
        raise ValueError(f"aggregate: {problem}")
    h, w, _ = cost.shape
    dirs = DIRECTIONS[directions]
    gl, gr = _gradients(h, w, dirs, reference_image, matched_image, "aggregate")
    if reference_image is None:
        tau = math.inf
    p = np.array([p1, p2, tau, q1, q2, slant], np.float32)
    cost = _as_kernel_input(cost, p, len(dirs), adaptive=reference_image is not None)
    out = _aggregate(sgm_cpu.to_device(cost), jnp.asarray(gl), jnp.asarray(gr), jnp.asarray(p),
                     directions=dirs, sign=-1 if view == "left" else 1)
    return np.asarray(out)


def _match_view(cost, p, dirs, gradients, *, sign: int, shear: bool):
    """The aggregated volume and its argmin of one view of :func:`match` (``cost`` checked;
    ``gradients``: the view's :func:`_gradients_of_gray`)."""
    gl, gr = gradients
    vol, raw = _aggregate_argmin(sgm_cpu.to_device(cost), jnp.asarray(gl), jnp.asarray(gr), jnp.asarray(p),
                                 directions=dirs, sign=sign, shear=shear, threads=sgm_cpu.default_threads())
    return np.asarray(vol), np.asarray(raw)


# ------------------------------------------------------------------- cross-based aggregation


def cross_arms(gray: np.ndarray, *, distance: int, intensity: float) -> np.ndarray:
    """MC-CNN's crosses (``adcensus.cu: cross``): for every pixel the first *excluded* coordinate
    of its left, right, up and down arms, ``(4, H, W)`` int32 (``-1`` / ``W`` / ``-1`` / ``H`` at
    the border). An arm always holds the adjacent pixel and then grows while the intensity
    differs from the centre's by less than ``intensity`` and the distance stays below
    ``distance``."""
    g = np.asarray(gray, np.float32)
    if g.ndim != 2:
        raise ValueError(f"cross_arms: gray must be (H, W), got {g.shape}")
    h, w = g.shape
    out = np.empty((4, h, w), np.int32)
    ys, xs = np.mgrid[0:h, 0:w]
    for k, (dy, dx) in enumerate(((0, -1), (0, 1), (-1, 0), (1, 0))):
        coord, limit, step = (xs, w, dx) if dx else (ys, h, dy)
        end = coord + step  # the adjacent pixel: always in the arm when inside the image
        alive = (end >= 0) & (end < limit)
        for dist in range(2, max(h, w) + 2):
            if not alive.any():
                break
            pos = coord + dist * step
            inside = (pos >= 0) & (pos < limit)
            yy = np.clip(ys + dist * dy, 0, h - 1)
            xx = np.clip(xs + dist * dx, 0, w - 1)
            ok = inside & (np.abs(g - g[yy, xx]) < intensity) & (dist < distance)
            end = np.where(alive, pos, end)  # a live arm's candidate; kept as the end if it fails
            alive &= ok
        out[k] = end
    return out


def cbca(
    cost: np.ndarray, arms_ref: np.ndarray, arms_match: np.ndarray, *, view: str = "left"
) -> np.ndarray:
    """One iteration of MC-CNN's cross-based cost aggregation (``adcensus.cu: cbca``).

    For a voxel ``(y, x, d)`` whose match ``x' = x -+ d`` is inside the image, the support is
    the rows strictly between the larger of the two pixels' upper arms and the smaller of their
    lower arms, and on each row ``yy`` the columns strictly inside the intersection of the
    reference pixel ``(yy, x)``'s horizontal arms with the match ``(yy, x')``'s (shifted back by
    the disparity); the new cost is the mean of the costs at ``d`` over the support. Voxels
    without a match keep their cost. Computed with running sums along each row, then along
    each column (Zhang et al.'s orthogonal integral images), per disparity.

    Args:
      cost: ``(H, W, D)`` costs (``+inf`` outside the image's matches).
      arms_ref, arms_match: ``(4, H, W)`` :func:`cross_arms` of the volume's own view and of
        the other view.
      view: ``'left'`` (match ``x - d``) or ``'right'`` (``x + d``).

    Returns:
      ``(H, W, D)`` float32.
    """
    cost = np.asarray(cost, np.float32)
    if cost.ndim != 3:
        raise ValueError(f"cbca: cost must be (H, W, D), got {cost.shape}")
    h, w, n_disp = cost.shape
    for name, a in (("arms_ref", arms_ref), ("arms_match", arms_match)):
        if np.shape(a) != (4, h, w):
            raise ValueError(f"cbca: {name} must be (4, {h}, {w}), got {np.shape(a)}")
    if view not in ("left", "right"):
        raise ValueError(f"cbca: view must be 'left' or 'right', got {view!r}")
    sign = -1 if view == "left" else 1
    out = cost.copy()
    xs = np.arange(w)[None, :]
    rows = np.arange(h)[:, None]
    for d in range(n_disp):
        xm = xs + sign * d  # the match's column
        has = ((xm >= 0) & (xm < w))[0]
        if not has.any():
            continue
        xmc = np.clip(xm, 0, w - 1)
        lo = np.maximum(arms_ref[0], arms_match[0][:, xmc[0]] - sign * d)
        hi = np.minimum(arms_ref[1], arms_match[1][:, xmc[0]] - sign * d)
        vals = np.where(np.isfinite(cost[:, :, d]), cost[:, :, d], 0.0).astype(np.float64)
        run = np.concatenate([np.zeros((h, 1)), np.cumsum(vals, axis=1)], axis=1)  # run[:, k] = sum of cols < k
        lo_c, hi_c = np.clip(lo + 1, 0, w), np.clip(hi, 0, w)
        row_sum = np.where(hi_c > lo_c, run[rows, hi_c] - run[rows, lo_c], 0.0)
        row_cnt = np.maximum(hi_c - lo_c, 0).astype(np.float64)
        top = np.maximum(arms_ref[2], arms_match[2][:, xmc[0]])
        bottom = np.minimum(arms_ref[3], arms_match[3][:, xmc[0]])
        col_sum = np.concatenate([np.zeros((1, w)), np.cumsum(row_sum, axis=0)], axis=0)
        col_cnt = np.concatenate([np.zeros((1, w)), np.cumsum(row_cnt, axis=0)], axis=0)
        t, b = np.clip(top + 1, 0, h), np.clip(bottom, 0, h)
        cols = np.arange(w)[None, :]
        s = np.where(b > t, col_sum[b, cols] - col_sum[t, cols], 0.0)
        n = np.where(b > t, col_cnt[b, cols] - col_cnt[t, cols], 0.0)
        new = np.where(n > 0, s / np.maximum(n, 1.0), cost[:, :, d])
        out[:, :, d] = np.where(has[None, :], new, cost[:, :, d]).astype(np.float32)
    return out


# ------------------------------------------------------------------------ left-right check


def right_disparity_from_left(volume: np.ndarray) -> np.ndarray:
    """The right view's integer disparities read from a left aggregated volume, as StereoSGBM's
    left-right check reads them: ``d_R(y, x') = argmin_d S_L(y, x' + d, d)`` over ``x' + d < W``
    (the first of equal minima), i.e. ``np.argmin`` of :func:`sand_jax.stereo.right_view_cost`
    of ``volume``; in C where the kernels build (no second volume).

    Args:
      volume: ``(H, W, D)`` left (aggregated) costs.

    Returns:
      ``(H, W)`` int32 in ``[0, D)``.
    """
    volume = np.asarray(volume, np.float32)
    if volume.ndim != 3 or min(volume.shape) < 1:
        raise ValueError(f"right_disparity_from_left: volume must be a non-empty (H, W, D), got shape {volume.shape}")
    if sgm_cpu.build_problem() is None:
        return sgm_cpu.right_argmin(volume)
    return np.argmin(stereo.right_view_cost(volume), axis=-1).astype(np.int32)


def lr_outliers(disp_left: np.ndarray, disp_right: np.ndarray, max_disparity: int) -> np.ndarray:
    """MC-CNN's outlier labels (``adcensus.cu: outlier_detection``) of integer disparities.

    A left pixel ``x`` with disparity ``d`` is a *match* (0) when ``|d - d_R(x - d)| < 1.1``;
    otherwise a *mismatch* (2) when some ``d'`` has ``|d' - d_R(x - d')| < 1.1`` (a consistent
    disparity exists, it was just not chosen), else an *occlusion* (1); ``x - d < 0`` is an
    occlusion.

    Args:
      disp_left, disp_right: ``(H, W)`` integer-valued disparities of the two views.
      max_disparity: ``D``.

    Integer maps with every level in ``[0, D)`` (what :func:`match` gives) are labelled in C
    where the kernels build (:func:`sand_jax.sgm_cpu.lr_outliers`, equal to the code below).

    Returns:
      ``(H, W)`` uint8 labels.
    """
    dl = np.asarray(disp_left)
    dr = np.asarray(disp_right, np.float64)
    if dl.ndim != 2 or dl.shape != dr.shape:
        raise ValueError(f"lr_outliers: need two (H, W) maps of one shape, got {dl.shape} and {dr.shape}")
    h, w = dl.shape
    n_disp = int(max_disparity)
    if (sgm_cpu.build_problem() is None and dl.size and np.all(dl == np.rint(dl)) and np.all(dr == np.rint(dr))
            and min(dl.min(), dr.min()) >= 0 and max(dl.max(), dr.max()) < n_disp):
        return sgm_cpu.lr_outliers(dl, dr, n_disp)  # integer levels of [0, D): in C, one pass per row
    di = dl.astype(np.int64)
    xs = np.arange(w)[None, :]
    rows = np.arange(h)[:, None]
    src = xs - di
    inside = src >= 0
    back = dr[rows, np.clip(src, 0, w - 1)]
    match = inside & (np.abs(dl - back) < 1.1)
    consistent_any = np.zeros((h, w), bool)
    if np.all(np.isfinite(dr)) and np.all(dr == np.rint(dr)):
        # Integer d_R: |d - d_R(x - d)| < 1.1 holds exactly for d = d_R(x') + (-1, 0, 1) at
        # x' = x - d, so each right pixel marks three left pixels (instead of D passes).
        e = dr.astype(np.int64)
        ys = np.broadcast_to(rows, (h, w))
        for delta in (-1, 0, 1):
            d = e + delta
            target = xs + d
            ok = (d >= 0) & (d < n_disp) & (target < w)
            consistent_any[ys[ok], target[ok]] = True
    else:
        for d in range(n_disp):
            s = xs - d
            ok = s >= 0
            consistent_any |= ok & (np.abs(d - dr[rows, np.clip(s, 0, w - 1)]) < 1.1)
    out = np.full((h, w), OUTLIER_OCCLUSION, np.uint8)
    out[inside & ~match & consistent_any] = OUTLIER_MISMATCH
    out[match] = OUTLIER_MATCH
    return out


_MISMATCH_DIRECTIONS = np.array([
    (0, 1), (-0.5, 1), (-1, 1), (-1, 0.5), (-1, 0), (-1, -0.5), (-1, -1), (-0.5, -1),
    (0, -1), (0.5, -1), (1, -1), (1, -0.5), (1, 0), (1, 0.5), (1, 1), (0.5, 1)], np.float64)  # (dx, dy)


def interpolate_outliers(disparity: np.ndarray, outliers: np.ndarray) -> np.ndarray:
    """MC-CNN's interpolation (``interpolate_occlusion`` then ``interpolate_mismatch``).

    An occluded pixel takes the disparity of the nearest match (label 0) to its left in its row
    (the background side), or to its right when there is none, and keeps its own when the row
    has none. A mismatched pixel then walks from itself in 16 directions (steps of 1 or 1/2 px,
    rounded half away from zero as CUDA's ``round``) to the first pixel that is not a mismatch,
    and takes the upper median (``sorted[n // 2]``) of the disparities found; it keeps its own
    when every walk leaves the image.

    Args:
      disparity: ``(H, W)`` disparities.
      outliers: ``(H, W)`` labels of :func:`lr_outliers`.

    A finite map is interpolated in C where the kernels build (:func:`sand_jax.sgm_cpu.interpolate`,
    the same walks, equal to the code below).

    Returns:
      ``(H, W)`` float32.
    """
    d = np.asarray(disparity, np.float32)
    o = np.asarray(outliers)
    if d.ndim != 2 or o.shape != d.shape:
        raise ValueError(f"interpolate_outliers: need (H, W) disparity and labels, got {d.shape} and {o.shape}")
    h, w = d.shape
    if sgm_cpu.build_problem() is None and np.isfinite(d).all():
        return sgm_cpu.interpolate(d, o, _MISMATCH_DIRECTIONS)  # the same walks in C
    filled = d.copy()
    for y in range(h):
        occ = np.flatnonzero(o[y] == OUTLIER_OCCLUSION)
        if not occ.size:
            continue
        good = np.flatnonzero(o[y] == OUTLIER_MATCH)
        if not good.size:
            continue
        k = np.searchsorted(good, occ) - 1  # the last match left of each occlusion
        left = np.where(k >= 0, good[np.maximum(k, 0)], -1)
        right = good[np.minimum(k + 1, good.size - 1)]
        src = np.where(left >= 0, left, right)
        filled[y, occ] = d[y, src]
    out = filled.copy()
    mism = np.argwhere(o == OUTLIER_MISMATCH)
    if not len(mism):
        return out
    is_mism = o == OUTLIER_MISMATCH
    rnd = lambda v: np.where(v >= 0, np.floor(v + 0.5), np.ceil(v - 0.5)).astype(np.int64)  # noqa: E731
    vals = np.full((len(mism), 16), np.nan, np.float64)
    for j, (ddx, ddy) in enumerate(_MISMATCH_DIRECTIONS):
        idx = np.arange(len(mism))  # the walks still going
        xx = mism[:, 1].astype(np.float64)
        yy = mism[:, 0].astype(np.float64)
        while idx.size:
            xi, yi = rnd(xx), rnd(yy)
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            hit = inside & ~is_mism[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
            vals[idx[hit], j] = filled[yi[hit], xi[hit]]
            go = inside & ~hit
            idx, xx, yy = idx[go], xx[go] + ddx, yy[go] + ddy
    srt = np.sort(vals, axis=1)  # NaN (nothing found) sorts last
    count = np.isfinite(vals).sum(axis=1)
    med = np.take_along_axis(srt, (count // 2)[:, None], axis=1)[:, 0]
    found_any = count > 0
    out[mism[found_any, 0], mism[found_any, 1]] = med[found_any]
    return out


# --------------------------------------------------------------------- subpixel and filters


def subpixel(disparity: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """MC-CNN's subpixel enhancement: ``d - (C+ - C-) / (2 (C+ + C- - 2 C0))`` clipped to
    ``[-1, 1]``, from the costs at ``d - 1, d, d + 1`` of the integer ``d``; ``d`` stays where
    ``d`` is 0 or ``D - 1``, the curvature is at most ``1e-5`` or a neighbour is infinite.

    Args:
      disparity: ``(H, W)`` integer-valued disparities.
      cost: ``(H, W, D)`` the (aggregated) costs.

    In C where the kernels build (:func:`sand_jax.sgm_cpu.subpixel`, the same float64
    arithmetic, equal to the code below).

    Returns:
      ``(H, W)`` float32.
    """
    di = np.asarray(disparity).astype(np.int64)
    cost = np.asarray(cost, np.float32)
    if cost.ndim != 3 or di.shape != cost.shape[:2]:
        raise ValueError(f"subpixel: need (H, W) disparity and (H, W, D) cost, got {di.shape} and {cost.shape}")
    n = cost.shape[-1]
    if di.min(initial=0) < 0 or di.max(initial=0) >= n:
        raise ValueError(f"subpixel: disparities must lie in [0, {n})")
    if sgm_cpu.build_problem() is None:
        return sgm_cpu.subpixel(di, cost)  # the same float64 arithmetic in C, one pass
    take = lambda i: np.take_along_axis(cost, np.clip(i, 0, n - 1)[..., None], axis=-1)[..., 0].astype(np.float64)  # noqa: E731
    cn, cz, cp = take(di - 1), take(di), take(di + 1)
    with np.errstate(invalid="ignore", over="ignore"):
        denom = 2.0 * (cp + cn - 2.0 * cz)
        ok = (di >= 1) & (di < n - 1) & np.isfinite(cn) & np.isfinite(cp) & np.isfinite(cz) & (denom > 1e-5)
        step = np.clip((cp - cn) / np.where(ok, denom, 1.0), -1.0, 1.0)
    return np.where(ok, di - step, di).astype(np.float32)


def _median_numpy(d: np.ndarray, size: int) -> np.ndarray:
    r = size // 2
    padded = np.pad(d, r, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(padded, (size, size)).reshape(*d.shape, -1)
    srt = np.sort(win, axis=-1)  # NaN (outside the image) sorts last
    count = np.isfinite(win).sum(axis=-1)
    return np.take_along_axis(srt, (count // 2)[..., None], axis=-1)[..., 0].astype(np.float32)


def median_filter(disparity: np.ndarray, size: int = 5) -> np.ndarray:
    """MC-CNN's ``median2d``: the upper median (``sorted[n // 2]``) of the ``size x size``
    window's pixels inside the image. ``(H, W)`` -> float32 ``(H, W)``.

    Where every window is whole (``size // 2`` pixels from the border) this is OpenCV's
    ``medianBlur``, which is used there for sizes 3 and 5 (its float32 limit) on finite maps;
    the border band, whose windows shrink (OpenCV replicates the edge instead), is computed
    as everywhere else: sorting each window in NumPy."""
    d = np.asarray(disparity, np.float32)
    if d.ndim != 2 or size < 1 or size % 2 == 0:
        raise ValueError(f"median_filter: need an (H, W) map and an odd size, got {d.shape} and {size}")
    r = size // 2
    h, w = d.shape
    if size not in (3, 5) or min(h, w) <= 3 * r or not np.isfinite(d).all():
        return _median_numpy(d, size)
    out = cv2.medianBlur(np.ascontiguousarray(d), size)
    # A band of r rows or columns only sees 2 r more of the image: sort those windows.
    out[:r] = _median_numpy(d[: 3 * r], size)[:r]
    out[h - r:] = _median_numpy(d[h - 3 * r:], size)[-r:]
    out[:, :r] = _median_numpy(d[:, : 3 * r], size)[:, :r]
    out[:, w - r:] = _median_numpy(d[:, w - 3 * r:], size)[:, -r:]
    return out


def _bilateral_kernel(sigma: float) -> np.ndarray:
    r = int(math.ceil(3 * sigma))
    return np.array([[math.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma)) for dx in range(-r, r + 1)]
                     for dy in range(-r, r + 1)])


def bilateral_filter(disparity: np.ndarray, *, sigma: float, threshold: float) -> np.ndarray:
    """MC-CNN's ``mean2d`` (its "bilateral filter"): per pixel the mean of the disparities in a
    ``(2 ceil(3 sigma) + 1)^2`` window weighted by ``exp(-(dx^2 + dy^2) / (2 sigma^2))``, over
    the pixels inside the image whose disparity differs from the centre's by less than
    ``threshold``. ``(H, W)`` -> float32 ``(H, W)``.

    Summed offset by offset (window rows, then columns): in C in float32 where the kernels
    build (:func:`sand_jax.sgm_cpu.bilateral`, 8 pixels per vector, within float32 rounding of
    the float64 sums), else with NumPy in float64."""
    d = np.asarray(disparity, np.float64)
    if d.ndim != 2 or not sigma > 0 or not threshold > 0 or not math.isfinite(sigma):
        raise ValueError(f"bilateral_filter: need an (H, W) map, finite sigma > 0 and threshold > 0, "
                         f"got {d.shape}, {sigma}, {threshold}")
    kernel = _bilateral_kernel(sigma)
    if sgm_cpu.build_problem() is None:
        return sgm_cpu.bilateral(d, kernel, threshold)
    return _bilateral_numpy(d, kernel, threshold)


def _bilateral_numpy(d: np.ndarray, kernel: np.ndarray, threshold: float) -> np.ndarray:
    r = kernel.shape[0] // 2
    h, w = d.shape
    padded = np.pad(d, r, constant_values=np.nan)
    total = np.zeros((h, w))
    weight = np.zeros((h, w))
    ok = np.empty((h, w), bool)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            k = kernel[dy + r, dx + r]
            q = padded[r + dy: r + dy + h, r + dx: r + dx + w]
            with np.errstate(invalid="ignore"):
                np.less(np.abs(q - d), threshold, out=ok)  # False for NaN (outside)
            total += np.where(ok, q, 0.0) * k
            weight += ok * k
    with np.errstate(invalid="ignore", divide="ignore"):
        return (total / weight).astype(np.float32)  # the centre always counts (NaN where it is NaN)


# -------------------------------------------------------------------------------- pipeline


def _cost_features(f1, f2, gray_l, gray_r, group_sizes, params: SGMParams):
    """The features and groups of :func:`match`'s cost (``params.cost``): the descriptors, the
    census transforms of the images' standardised grey (``gray_l``, ``gray_r``, of the
    features' size), or both side by side (the census one more group)."""
    if params.cost == "sand":
        return f1, f2, group_sizes
    c1, c2 = _census_of_gray(gray_l, params.census_radius), _census_of_gray(gray_r, params.census_radius)
    if params.cost == "census":
        return c1, c2, None
    f1, f2 = np.asarray(f1, np.float32), np.asarray(f2, np.float32)
    sizes = tuple(int(s) for s in (group_sizes or (f1.shape[-1],)))
    return (np.concatenate([f1, c1], axis=-1), np.concatenate([f2, c2], axis=-1), (*sizes, c1.shape[-1]))


def _census_cost(f1, f2, gray_l, gray_r, max_disparity, group_sizes, params: SGMParams) -> np.ndarray:
    """:func:`sand_cost` of :func:`_cost_features`' maps in C without building them: the census
    as bit masks whose Hamming distance gives its cosine (``census``: alone; ``sand+census``:
    beside the descriptors' groups). The same cost to float32 rounding."""
    n_disp = _levels("match", max_disparity)
    r = params.census_radius
    n_bits = (2 * r + 1) ** 2 - 1
    census = (sgm_cpu.census_bits(gray_l, r), sgm_cpu.census_bits(gray_r, r), n_bits)
    h, w = gray_l.shape
    if params.cost == "census":
        empty = np.zeros((h, w, 0), np.float32)
        return sgm_cpu.dot_cost(empty, empty, n_disp, 1, group_sizes=(), census=census)
    f1, f2, sizes = _check_features("match", f1, f2, group_sizes)
    return sgm_cpu.dot_cost(f1, f2, n_disp, len(sizes) + 1, group_sizes=sizes, census=census)


def match(
    f1: np.ndarray,
    f2: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    *,
    max_disparity: int,
    group_sizes: Sequence[int] | None = None,
    params: SGMParams = DEFAULT_PARAMS,
) -> SGMResult:
    """MC-CNN's stereo method on SAND features (module docstring): cost, cross-based
    aggregation, SGM, the left-right check and interpolation, subpixel enhancement, median and
    bilateral filters, each as ``params`` says.

    Args:
      f1, f2: ``(H, W, C)`` left and right dense features.
      left, right: ``(H, W[, 3])`` the images (for the adaptive penalties and the crosses).
      max_disparity: ``D``.
      group_sizes: the features' channel groups (None: one group).
      params: :class:`SGMParams`.

    Returns:
      :class:`SGMResult` (dense).
    """
    if not isinstance(params, SGMParams):
        raise ValueError(f"match: params must be an SGMParams, got {type(params).__name__}")
    # The images first: the census cost is computed from them at the features' size.
    gray_l, gray_r = standardized_gray(left), standardized_gray(right)
    hw = tuple(np.shape(f1)[:2])
    if gray_l.shape != hw or gray_r.shape != hw:
        raise ValueError(f"match: images {gray_l.shape} and {gray_r.shape} do not match the features' {hw}")
    if params.cost != "sand" and params.census_radius <= sgm_cpu.CENSUS_MAX_RADIUS and sgm_cpu.build_problem() is None:
        cost_l = _census_cost(f1, f2, gray_l, gray_r, max_disparity, group_sizes, params)
    else:
        f1, f2, group_sizes = _cost_features(f1, f2, gray_l, gray_r, group_sizes, params)
        cost_l = sand_cost(f1, f2, max_disparity=max_disparity, group_sizes=group_sizes)
    contrast = cost_contrast(cost_l) if params.normalize_cost else 1.0
    h, w, n_disp = cost_l.shape
    use_cbca = params.cbca_before or params.cbca_after
    results = {}
    if not use_cbca:  # SGM straight on the cost: the right view's volume is read from the left one
        cost_l = _check_cost("match", cost_l, divide_by=contrast)  # rescaled in the checking pass
        dirs = DIRECTIONS[params.directions]
        p = np.array([params.p1, params.p2, params.tau, params.q1, params.q2, params.slant], np.float32)
        grads_l = _gradients_of_gray(dirs, gray_l, gray_r)
        results["left"] = _match_view(cost_l, p, dirs, grads_l, sign=-1, shear=False)
        if params.lr_check and params.right_view == "sgm":
            grads_r = _gradients_of_gray(dirs, gray_r, gray_l)
            results["right"] = _match_view(cost_l, p, dirs, grads_r, sign=1, shear=True)
    else:  # cross-based aggregation needs each view's own volume
        if params.normalize_cost:
            cost_l /= np.float32(contrast)
        views = [("left", cost_l, left, right, gray_l, gray_r)]
        if params.lr_check and params.right_view == "sgm":
            views.append(("right", stereo.right_view_cost(cost_l), right, left, gray_r, gray_l))
    for view, cost, ref, other, g_ref, g_other in views if use_cbca else ():
        arms_ref = cross_arms(g_ref, distance=params.cbca_distance, intensity=params.cbca_intensity)
        arms_other = cross_arms(g_other, distance=params.cbca_distance, intensity=params.cbca_intensity)
        for _ in range(params.cbca_before):
            cost = cbca(cost, arms_ref, arms_other, view=view)
        cost = aggregate(cost, p1=params.p1, p2=params.p2, directions=params.directions,
                         reference_image=ref, matched_image=other, tau=params.tau, q1=params.q1,
                         q2=params.q2, slant=params.slant, view=view)
        for _ in range(params.cbca_after):
            cost = cbca(cost, arms_ref, arms_other, view=view)
        results[view] = (cost, np.argmin(cost, axis=-1).astype(np.int32))
    cost, raw = results["left"]
    if params.lr_check and params.right_view == "left":
        results["right"] = (None, right_disparity_from_left(cost))
    disparity = raw.astype(np.float32)
    outliers = np.zeros((h, w), np.uint8)
    if params.lr_check:
        outliers = lr_outliers(raw, results["right"][1], n_disp)
        disparity = interpolate_outliers(disparity, outliers)
    if params.subpixel:
        disparity = subpixel(np.rint(disparity), cost)
    if params.median > 1:
        disparity = median_filter(disparity, params.median)
    if params.blur_sigma > 0:
        disparity = bilateral_filter(disparity, sigma=params.blur_sigma, threshold=params.blur_threshold)
    return SGMResult(disparity.astype(np.float32), np.ones((h, w), bool), outliers, raw)
