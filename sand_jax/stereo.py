"""Winner-take-all stereo from dense descriptors (paper section 4).

For a rectified pair with dense features ``F1`` (left) and ``F2`` (right), the matching cost of
left pixel ``(x, y)`` at disparity ``delta`` is the Euclidean descriptor distance
``C(x, y, delta) = ||F1(x, y) - F2(x - delta, y)||`` for ``delta = 0 .. D - 1`` (``x - delta < 0``
has no candidate and costs ``inf``). The disparity is ``argmin_delta C``, optionally refined to
sub-pixel precision by a parabola through the costs at ``delta - 1, delta, delta + 1``, and
optionally filtered by a left-right consistency check against the right view's own WTA
disparity, ``argmin_delta ||F2(x', y) - F1(x' + delta, y)||``.

Rows of a rectified pair are independent, so the cost volume is built a block of rows at a time:
memory stays bounded by ``max_elements`` floats (plus the ``(H, W)`` outputs) whatever the image
size, e.g. a 500 x 741 image with 64 disparities and 32 channels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["WTAResult", "cost_volume", "right_view_cost", "wta_disparity"]

DEFAULT_MAX_ELEMENTS = 1 << 22  # 4 M floats = 16 MiB per block


class WTAResult(NamedTuple):
    """Winner-take-all disparities.

    Attributes:
      disparity: ``(H, W)`` float32 left-view disparity (``x_right = x_left - disparity``).
      valid: ``(H, W)`` bool; False where the left-right check failed (all True without it).
      disparity_right: ``(H, W)`` float32 right-view disparity (``x_left = x_right + d``).
      cost: ``(H, W)`` float32 descriptor distance at the chosen integer disparity.
    """

    disparity: np.ndarray
    valid: np.ndarray
    disparity_right: np.ndarray
    cost: np.ndarray


def _check(f1: np.ndarray, f2: np.ndarray, max_disparity: int) -> tuple[np.ndarray, np.ndarray]:
    f1 = np.asarray(f1, np.float32)
    f2 = np.asarray(f2, np.float32)
    if f1.ndim != 3 or f1.shape != f2.shape:
        raise ValueError(
            f"stereo: features must be two (H, W, C) maps of the same shape, got {f1.shape} and {f2.shape}"
        )
    if int(max_disparity) < 1:
        raise ValueError(f"stereo: max_disparity must be >= 1, got {max_disparity}")
    return f1, f2


def _block_cost(f1: np.ndarray, f2: np.ndarray, n_disp: int) -> np.ndarray:
    """``(rows, W, C)`` blocks -> left cost volume ``(rows, W, n_disp)`` (inf where x < delta)."""
    rows, w, _ = f1.shape
    cost = np.full((rows, w, n_disp), np.inf, np.float32)
    for d in range(min(n_disp, w)):
        diff = f1[:, d:] - f2[:, : w - d]
        cost[:, d:, d] = np.sqrt(np.einsum("rwc,rwc->rw", diff, diff))
    return cost


def cost_volume(f1: np.ndarray, f2: np.ndarray, max_disparity: int) -> np.ndarray:
    """The full left cost volume ``(H, W, D)``, ``C[y, x, d] = ||F1(x, y) - F2(x - d, y)||``.

    For inspection and tests on small images; :func:`wta_disparity` never materialises it.

    Args:
      f1, f2: ``(H, W, C)`` left and right dense features.
      max_disparity: ``D``, the number of disparity levels ``0 .. D - 1``.
    """
    f1, f2 = _check(f1, f2, max_disparity)
    return _block_cost(f1, f2, int(max_disparity))


def right_view_cost(cost: np.ndarray) -> np.ndarray:
    """The right view's volume of a left cost volume: ``C_R[y, x', d] = C_L[y, x' + d, d]``
    (the cost of right pixel ``x'`` matching left pixel ``x' + d``), ``+inf`` where
    ``x' + d >= W``.

    Args:
      cost: ``(H, W, D)`` left volume (:func:`cost_volume` or any cost of the same layout).

    Returns:
      ``(H, W, D)`` float32.
    """
    cost = np.asarray(cost, np.float32)
    if cost.ndim != 3:
        raise ValueError(f"right_view_cost: cost must be (H, W, D), got shape {cost.shape}")
    w, n_disp = cost.shape[1], cost.shape[2]
    out = np.full_like(cost, np.inf)
    for d in range(min(n_disp, w)):
        out[:, : w - d, d] = cost[:, d:, d]
    return out


def _subpixel(cost: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Parabola vertex offset in [-0.5, 0.5] around the integer minimum (0 at the ends)."""
    n = cost.shape[-1]
    lo = np.clip(best - 1, 0, n - 1)
    hi = np.clip(best + 1, 0, n - 1)
    take = lambda i: np.take_along_axis(cost, i[..., None], axis=-1)[..., 0]  # noqa: E731
    c0, cm, cp = take(best), take(lo), take(hi)
    ok = (best > 0) & (best < n - 1) & np.isfinite(cm) & np.isfinite(cp)
    denom = cm - 2.0 * c0 + cp
    ok &= denom > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(ok, (cm - cp) / (2.0 * np.where(ok, denom, 1.0)), 0.0)
    return np.clip(offset, -0.5, 0.5)


def wta_disparity(
    f1: np.ndarray,
    f2: np.ndarray,
    *,
    max_disparity: int,
    subpixel: bool = False,
    lr_threshold: float | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> WTAResult:
    """Winner-take-all disparity from descriptor distances.

    Args:
      f1: ``(H, W, C)`` left-image features.
      f2: ``(H, W, C)`` right-image features (rectified: matches lie on the same row).
      max_disparity: ``D``: disparities ``0 .. D - 1`` are searched.
      subpixel: refine each integer minimum with a parabola through its neighbours' costs.
      lr_threshold: when set, a left pixel is valid only if the right view's disparity at
        ``x - round(d)`` agrees with ``d`` within this many pixels.
      max_elements: memory bound in floats for one block of the cost volume (and one
        ``(rows, W, C)`` difference); at least one row is processed at a time.

    Returns:
      :class:`WTAResult`. Ties between disparities resolve to the smallest.
    """
    f1, f2 = _check(f1, f2, max_disparity)
    h, w, c = f1.shape
    n_disp = int(max_disparity)
    rows = max(1, int(max_elements) // (w * max(n_disp, c)))
    disp_l = np.zeros((h, w), np.float32)
    disp_r = np.zeros((h, w), np.float32)
    best_cost = np.zeros((h, w), np.float32)
    for y0 in range(0, h, rows):
        y1 = min(h, y0 + rows)
        cost_l = _block_cost(f1[y0:y1], f2[y0:y1], n_disp)
        # The right view's volume is the left one sheared: C_R[x', d] = C_L[x' + d, d].
        cost_r = np.full_like(cost_l, np.inf)
        for d in range(min(n_disp, w)):
            cost_r[:, : w - d, d] = cost_l[:, d:, d]
        best_l = np.argmin(cost_l, axis=-1)
        best_r = np.argmin(cost_r, axis=-1)
        best_cost[y0:y1] = np.take_along_axis(cost_l, best_l[..., None], axis=-1)[..., 0]
        dl = best_l.astype(np.float32)
        dr = best_r.astype(np.float32)
        if subpixel:
            dl = dl + _subpixel(cost_l, best_l)
            dr = dr + _subpixel(cost_r, best_r)
        disp_l[y0:y1] = dl
        disp_r[y0:y1] = dr
    valid = np.ones((h, w), bool)
    if lr_threshold is not None:
        xs = np.arange(w)[None, :] - np.rint(disp_l).astype(np.int64)
        inside = xs >= 0
        back = np.take_along_axis(disp_r, np.clip(xs, 0, w - 1), axis=1)
        valid = inside & (np.abs(back - disp_l) <= float(lr_threshold))
    return WTAResult(disp_l, valid, disp_r, best_cost)
