"""Evaluation metrics: descriptor distance distributions, matching and stereo accuracy.

Pure numpy; every function checks its shapes at the top and raises a ``ValueError`` naming the
offending shape. Percentages are in [0, 100].

Conventions:
  * points are ``(x, y)``, x to the right, y down, pixel centres at integers;
  * a "correct" match or keypoint is one whose error is ``<= t`` (PCK, MMA, homography accuracy);
    a "bad" pixel is one whose error is ``> t`` (the Middlebury/KITTI convention), so on the same
    set ``bad(t) == 100 - pck(t)``.

References:
  * table 1 of Spencer et al., "Scale-Adaptive Neural Dense Features", CVPR 2019 (mu+, mu-, AUC);
  * Scharstein & Szeliski 2002 (bad-pixel rates); Dusmanu et al. 2019, D2-Net (mean matching
    accuracy); DeTone et al. 2018, SuperPoint (homography corner error).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from sand_jax.geometry import apply_homography

__all__ = [
    "DistanceStats",
    "auc",
    "bad_pixel_rates",
    "distance_stats",
    "end_point_error",
    "euclidean",
    "hamming",
    "homography_accuracy",
    "homography_corner_error",
    "mean_matching_accuracy",
    "pck",
    "PCK_THRESHOLDS",
    "MMA_THRESHOLDS",
    "BAD_PIXEL_THRESHOLDS",
    "HOMOGRAPHY_THRESHOLDS",
]

PCK_THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0, 10.0)
MMA_THRESHOLDS: tuple[float, ...] = tuple(float(t) for t in range(1, 11))
BAD_PIXEL_THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 4.0)
HOMOGRAPHY_THRESHOLDS: tuple[float, ...] = (1.0, 3.0, 5.0)


class DistanceStats(NamedTuple):
    """Summary of one negative strategy (paper table 1).

    Attributes:
      mu_pos: mean positive distance (lower is better).
      mu_neg: mean negative distance (higher is better).
      auc: P(negative farther than its own positive), ties 1/2, in percent.
      n_pos: number of positives that have at least one valid negative.
      n_neg: number of valid negatives.
    """

    mu_pos: float
    mu_neg: float
    auc: float
    n_pos: int
    n_neg: int


# --------------------------------------------------------------------------------- distances


def euclidean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis, broadcasting the leading axes.

    Args:
      a: ``(..., D)`` float descriptors.
      b: ``(..., D)`` float descriptors, broadcastable against ``a``.

    Returns:
      ``(...)`` float64 distances.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.ndim < 1 or b.ndim < 1 or a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"euclidean: descriptors must share the last axis, got {a.shape} and {b.shape}"
        )
    return np.sqrt(np.sum((a - b) ** 2, axis=-1))


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.int64)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distance between packed binary descriptors (e.g. ORB, 32 bytes = 256 bits).

    Args:
      a: ``(..., B)`` uint8, bits packed into bytes.
      b: ``(..., B)`` uint8, broadcastable against ``a``.

    Returns:
      ``(...)`` int64 number of differing bits.
    """
    a = np.asarray(a)
    b = np.asarray(b)
    if a.dtype != np.uint8 or b.dtype != np.uint8:
        raise ValueError(f"hamming: packed uint8 descriptors required, got {a.dtype}, {b.dtype}")
    if a.ndim < 1 or b.ndim < 1 or a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"hamming: descriptors must share the last axis, got {a.shape} and {b.shape}"
        )
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=-1)


# ------------------------------------------------------------------- distance distributions


def _check_pos_neg(
    name: str, d_pos: np.ndarray, d_neg: np.ndarray, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d_pos = np.asarray(d_pos, np.float64)
    d_neg = np.asarray(d_neg, np.float64)
    if d_pos.ndim != 1:
        raise ValueError(f"{name}: d_pos must be (N,), got shape {d_pos.shape}")
    if d_neg.ndim != 2 or d_neg.shape[0] != d_pos.shape[0]:
        raise ValueError(
            f"{name}: d_neg must be (N, n) with N = {d_pos.shape[0]}, got shape {d_neg.shape}"
        )
    if mask is None:
        mask = np.ones(d_neg.shape, bool)
    else:
        mask = np.asarray(mask, bool)
        if mask.shape == d_pos.shape:
            mask = np.broadcast_to(mask[:, None], d_neg.shape)
        elif mask.shape != d_neg.shape:
            raise ValueError(
                f"{name}: mask must be (N,) or (N, n) = {d_neg.shape}, got shape {mask.shape}"
            )
    return d_pos, d_neg, mask


def auc(d_pos: np.ndarray, d_neg: np.ndarray, *, mask: np.ndarray | None = None) -> float:
    """Probability that a negative is farther than its own positive, in percent.

    ``AUC = mean over valid (i, j) of [d_neg[i, j] > d_pos[i]] + 1/2 [d_neg[i, j] == d_pos[i]]``,
    the area under the ROC curve of a per-positive ranking (paper table 1).

    Args:
      d_pos: ``(N,)`` distance of each positive pair.
      d_neg: ``(N, n)`` distances from the first point of positive ``i`` to its ``n`` negatives.
      mask: optional ``(N,)`` (per positive) or ``(N, n)`` (per negative) validity.

    Returns:
      AUC in percent; NaN when no negative is valid.
    """
    d_pos, d_neg, mask = _check_pos_neg("auc", d_pos, d_neg, mask)
    if not mask.any():
        return float("nan")
    pos = d_pos[:, None]
    score = (d_neg > pos).astype(np.float64) + 0.5 * (d_neg == pos)
    return float(100.0 * score[mask].mean())


def distance_stats(
    d_pos: np.ndarray, d_neg: np.ndarray, *, mask: np.ndarray | None = None
) -> DistanceStats:
    """mu+, mu- and AUC of one negative strategy (paper table 1).

    Args:
      d_pos: ``(N,)`` positive distances.
      d_neg: ``(N, n)`` negative distances, row ``i`` belonging to positive ``i``.
      mask: optional ``(N,)`` or ``(N, n)`` validity. mu+ averages the positives with at least one
        valid negative, mu- and AUC the valid negatives.

    Returns:
      :class:`DistanceStats` (NaN fields when nothing is valid).
    """
    d_pos, d_neg, mask = _check_pos_neg("distance_stats", d_pos, d_neg, mask)
    pos_ok = mask.any(axis=1)
    if not pos_ok.any():
        nan = float("nan")
        return DistanceStats(nan, nan, nan, 0, 0)
    return DistanceStats(
        mu_pos=float(d_pos[pos_ok].mean()),
        mu_neg=float(d_neg[mask].mean()),
        auc=auc(d_pos, d_neg, mask=mask),
        n_pos=int(pos_ok.sum()),
        n_neg=int(mask.sum()),
    )


# ------------------------------------------------------------------------------- matching


def _thresholds(name: str, thresholds: Sequence[float]) -> np.ndarray:
    t = np.asarray(thresholds, np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"{name}: thresholds must be a non-empty 1-D sequence, got {t.shape}")
    return t


def pck(errors: np.ndarray, thresholds: Sequence[float] = PCK_THRESHOLDS) -> np.ndarray:
    """Percentage of correct keypoints: ``100 * mean(errors <= t)`` for every threshold.

    Args:
      errors: ``(N,)`` non-negative localisation errors in pixels (``inf`` for a point that got no
        prediction: it is never correct).
      thresholds: ``(T,)`` pixel thresholds.

    Returns:
      ``(T,)`` float64 percentages; NaN when ``N == 0``.
    """
    errors = np.asarray(errors, np.float64)
    if errors.ndim != 1:
        raise ValueError(f"pck: errors must be (N,), got shape {errors.shape}")
    t = _thresholds("pck", thresholds)
    if errors.size == 0:
        return np.full(t.shape, np.nan)
    return 100.0 * (errors[:, None] <= t[None, :]).mean(axis=0)


def mean_matching_accuracy(
    errors_per_pair: Sequence[np.ndarray], thresholds: Sequence[float] = MMA_THRESHOLDS
) -> np.ndarray:
    """Mean matching accuracy (D2-Net): per pair, the percentage of matches whose reprojection
    error is ``<= t``, averaged over pairs.

    A pair with no match at all scores 0 (a method that finds nothing is not rewarded by being
    left out of the mean).

    Args:
      errors_per_pair: a list of ``(M_k,)`` arrays, the errors of the matches of pair ``k``.
      thresholds: ``(T,)`` pixel thresholds.

    Returns:
      ``(T,)`` float64 percentages; NaN for an empty list.
    """
    t = _thresholds("mean_matching_accuracy", thresholds)
    if len(errors_per_pair) == 0:
        return np.full(t.shape, np.nan)
    rows = []
    for k, e in enumerate(errors_per_pair):
        e = np.asarray(e, np.float64)
        if e.ndim != 1:
            raise ValueError(
                f"mean_matching_accuracy: pair {k} errors must be (M,), got shape {e.shape}"
            )
        rows.append(np.zeros(t.shape) if e.size == 0 else pck(e, t))
    return np.mean(rows, axis=0)


def homography_corner_error(
    h_est: np.ndarray | None, h_gt: np.ndarray, image_hw: tuple[int, int]
) -> float:
    """Mean distance between the image corners mapped by the estimated and the true homography.

    The corners are the outer pixel centres ``(0, 0), (W-1, 0), (W-1, H-1), (0, H-1)`` of the
    first image (SuperPoint's criterion, in this project's pixel convention).

    Args:
      h_est: ``(3, 3)`` estimated homography mapping image 1 to image 2, or None (no estimate:
        the error is ``inf``).
      h_gt: ``(3, 3)`` ground-truth homography.
      image_hw: ``(H, W)`` of image 1.

    Returns:
      The mean corner error in pixels (``inf`` where either homography sends a corner to
      infinity or ``h_est`` is None).
    """
    h_gt = np.asarray(h_gt, np.float64)
    if h_gt.shape != (3, 3):
        raise ValueError(f"homography_corner_error: h_gt must be (3, 3), got {h_gt.shape}")
    if h_est is None:
        return float("inf")
    h_est = np.asarray(h_est, np.float64)
    if h_est.shape != (3, 3):
        raise ValueError(f"homography_corner_error: h_est must be (3, 3), got {h_est.shape}")
    if not (np.all(np.isfinite(h_est)) and np.all(np.isfinite(h_gt))):
        return float("inf")  # apply_homography refuses non-finite matrices
    h, w = image_hw
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    # A corner sent to infinity (homogeneous w == 0) comes back as an inf/nan row.
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(
            apply_homography(h_est, corners) - apply_homography(h_gt, corners), axis=1
        )
    if not np.all(np.isfinite(err)):
        return float("inf")
    return float(err.mean())


def homography_accuracy(
    corner_errors: np.ndarray, thresholds: Sequence[float] = HOMOGRAPHY_THRESHOLDS
) -> np.ndarray:
    """Percentage of pairs whose homography corner error is ``<= t``.

    Args:
      corner_errors: ``(P,)`` mean corner errors per pair (``inf`` for a failed estimate).
      thresholds: ``(T,)`` pixel thresholds.

    Returns:
      ``(T,)`` float64 percentages.
    """
    corner_errors = np.asarray(corner_errors, np.float64)
    if corner_errors.ndim != 1:
        raise ValueError(
            f"homography_accuracy: corner_errors must be (P,), got shape {corner_errors.shape}"
        )
    return pck(corner_errors, thresholds)


# --------------------------------------------------------------------------------- stereo


def _check_disparity(
    name: str,
    pred: np.ndarray,
    gt: np.ndarray,
    gt_valid: np.ndarray | None,
    pred_valid: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(
            f"{name}: pred and gt must be the same (H, W), got {pred.shape} and {gt.shape}"
        )
    gv = np.isfinite(gt) if gt_valid is None else np.asarray(gt_valid, bool) & np.isfinite(gt)
    pv = np.isfinite(pred) if pred_valid is None else np.asarray(pred_valid, bool) & np.isfinite(pred)
    if gv.shape != gt.shape or pv.shape != gt.shape:
        raise ValueError(
            f"{name}: validity masks must be (H, W) = {gt.shape}, got {gv.shape} and {pv.shape}"
        )
    return pred, gt, gv, pv


def bad_pixel_rates(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    thresholds: Sequence[float] = BAD_PIXEL_THRESHOLDS,
    gt_valid: np.ndarray | None = None,
    pred_valid: np.ndarray | None = None,
) -> np.ndarray:
    """Percentage of ground-truth pixels whose disparity error is ``> t``.

    Pixels without a prediction (``pred_valid`` False, e.g. rejected by a left-right check, or a
    non-finite prediction) count as bad at every threshold, so a sparse method is not rewarded
    for abstaining; report :func:`end_point_error`'s density beside it.

    Args:
      pred: ``(H, W)`` predicted disparity.
      gt: ``(H, W)`` ground-truth disparity; non-finite values are invalid.
      thresholds: ``(T,)`` pixel thresholds.
      gt_valid: optional ``(H, W)`` bool, ANDed with ``isfinite(gt)``.
      pred_valid: optional ``(H, W)`` bool, ANDed with ``isfinite(pred)``.

    Returns:
      ``(T,)`` float64 percentages over valid ground truth; NaN if none is valid.
    """
    pred, gt, gv, pv = _check_disparity("bad_pixel_rates", pred, gt, gt_valid, pred_valid)
    t = _thresholds("bad_pixel_rates", thresholds)
    if not gv.any():
        return np.full(t.shape, np.nan)
    err = np.where(pv, np.abs(pred - np.where(gv, gt, 0.0)), np.inf)[gv]
    return 100.0 * (err[:, None] > t[None, :]).mean(axis=0)


def end_point_error(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    gt_valid: np.ndarray | None = None,
    pred_valid: np.ndarray | None = None,
) -> tuple[float, float]:
    """Mean absolute disparity error (end-point error of a 1-D flow) and prediction density.

    Args:
      pred, gt, gt_valid, pred_valid: as in :func:`bad_pixel_rates`.

    Returns:
      ``(epe, density)``: EPE in pixels over pixels where both ground truth and prediction are
      valid, and the percentage of valid ground-truth pixels that have a prediction. NaN EPE when
      that set is empty.
    """
    pred, gt, gv, pv = _check_disparity("end_point_error", pred, gt, gt_valid, pred_valid)
    both = gv & pv
    if not gv.any():
        return float("nan"), float("nan")
    density = 100.0 * both.sum() / gv.sum()
    if not both.any():
        return float("nan"), float(density)
    return float(np.abs(pred[both] - gt[both]).mean()), float(density)
