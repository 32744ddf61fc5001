"""Keypoint matching on homography-related pairs: mean matching accuracy and homography accuracy.

The protocol of Dusmanu et al., "D2-Net", CVPR 2019 (on HPatches), with the detector held fixed so
that only the descriptors differ: the same Shi-Tomasi corners (:func:`detect_keypoints`) are given
to every method, matched by mutual nearest neighbours of the method's descriptors
(:func:`mutual_nearest_neighbours`), and a match is correct at ``t`` px when the ground-truth
homography (:func:`fit_homography`) maps its first keypoint within ``t`` px of the second (MMA).
The homography estimated from the matches by RANSAC is scored by its mean corner error, as in
DeTone et al., "SuperPoint", CVPR Workshops 2018 (:func:`sand_jax.evaluation.metrics.homography_corner_error`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from sand_jax.evaluation import metrics
from sand_jax.evaluation.baselines import to_gray_uint8
from sand_jax.data.record import PairRecord
from sand_jax.evaluation.eval_points import Method, check_records
from sand_jax.geometry import apply_homography
from sand_jax.evaluation.neighbours import nearest_neighbours

__all__ = ["detect_keypoints", "fit_homography", "keypoint_matching", "mutual_nearest_neighbours"]


def detect_keypoints(
    image: np.ndarray, *, max_keypoints: int = 500, min_distance: float = 3.0
) -> np.ndarray:
    """Shi-Tomasi corners (``cv2.goodFeaturesToTrack``, quality 0.01).

    The same keypoints are given to every method, so the comparison is of descriptors only.

    Args:
      image: ``(H, W, 3)``, ``(H, W, 1)`` or ``(H, W)``, float in [0, 1] or uint8.
      max_keypoints: at most this many corners, strongest first.
      min_distance: minimum distance in pixels between two corners.

    Returns:
      ``(K, 2)`` float32 (x, y), ``K <= max_keypoints``.
    """
    gray = to_gray_uint8(np.asarray(image))
    corners = cv2.goodFeaturesToTrack(
        gray, maxCorners=int(max_keypoints), qualityLevel=0.01, minDistance=float(min_distance)
    )
    if corners is None:
        return np.zeros((0, 2), np.float32)
    return corners.reshape(-1, 2).astype(np.float32)


def mutual_nearest_neighbours(
    d1: np.ndarray, d2: np.ndarray, *, binary: bool = False
) -> np.ndarray:
    """Index pairs ``(i, j)`` where ``d2[j]`` is the nearest to ``d1[i]`` and vice versa.

    Args:
      d1: ``(K1, D)`` descriptors (packed uint8 when ``binary``).
      d2: ``(K2, D)`` descriptors.
      binary: Hamming distance on packed bits instead of Euclidean.

    Returns:
      ``(M, 2)`` int64, in increasing ``i``. A row holding a NaN or inf (in either set) never
      matches, and the other rows match as if it were absent.
    """
    d1, d2 = np.asarray(d1), np.asarray(d2)
    if d1.ndim != 2 or d2.ndim != 2 or d1.shape[1] != d2.shape[1]:
        raise ValueError(f"mutual_nearest_neighbours: d1 (K1, D) and d2 (K2, D) must share D, "
                         f"got {d1.shape} and {d2.shape}")
    rows1, rows2 = _finite_rows(d1, binary), _finite_rows(d2, binary)
    if rows1.size == 0 or rows2.size == 0:
        return np.zeros((0, 2), np.int64)
    f1, f2 = d1[rows1], d2[rows2]
    fwd, _ = nearest_neighbours(f1, f2, binary=binary)
    bwd, _ = nearest_neighbours(f2, f1, binary=binary)
    i = np.arange(f1.shape[0])
    keep = bwd[fwd] == i
    return np.stack([rows1[keep], rows2[fwd[keep]]], axis=1).astype(np.int64)


def _finite_rows(d: np.ndarray, binary: bool) -> np.ndarray:
    """Indices of the rows without NaN or inf (every row of packed binary descriptors)."""
    if binary or not np.issubdtype(d.dtype, np.floating):
        return np.arange(d.shape[0])
    return np.flatnonzero(np.all(np.isfinite(d), axis=1))


def fit_homography(record: PairRecord, *, tolerance: float = 0.05) -> np.ndarray:
    """The exact homography behind a record's correspondences (least squares on all of them).

    Args:
      record: a ``PairRecord`` whose valid matches ``(x1, y1, x2, y2)`` are related by one
        homography (e.g. from :class:`sand_jax.data.homography.HomographyPairs`).
      tolerance: largest accepted residual in pixels.

    Returns:
      ``(3, 3)`` float64 homography mapping image-1 points to image-2 points.

    Raises:
      ValueError: when fewer than 4 matches are valid or the best homography leaves a residual
        above ``tolerance`` pixels (the record is not homography-related).
    """
    m = np.asarray(record.matches, np.float64)[np.asarray(record.valid, bool)]
    if m.shape[0] < 4:
        raise ValueError(f"fit_homography: {m.shape[0]} valid matches, need at least 4")
    h, _ = cv2.findHomography(m[:, :2], m[:, 2:], 0)
    if h is None:
        raise ValueError("fit_homography: degenerate correspondences")
    residual = np.linalg.norm(apply_homography(h, m[:, :2]) - m[:, 2:], axis=1).max()
    if residual > tolerance:
        raise ValueError(
            f"fit_homography: the correspondences are not a homography (max residual {residual:.3g} px)"
        )
    return h


def keypoint_matching(
    method: Method,
    records: Sequence[PairRecord],
    *,
    keypoints: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    max_keypoints: int = 500,
    mma_thresholds: Sequence[float] = metrics.MMA_THRESHOLDS,
    homography_thresholds: Sequence[float] = metrics.HOMOGRAPHY_THRESHOLDS,
    ransac_threshold: float = 3.0,
) -> dict[str, Any]:
    """Mutual-nearest-neighbour matching of detected keypoints on homography-related pairs.

    Per record: keypoints of both images (:func:`detect_keypoints` unless given), the method's
    descriptors there, mutual nearest neighbours; a match ``(k1, k2)`` has error
    ``||H k1 - k2||`` with ``H`` the ground-truth homography (:func:`fit_homography`).
    ``cv2.findHomography`` (RANSAC, ``ransac_threshold`` px, OpenCV RNG seeded 0 per pair)
    on the matches gives the estimate scored by its mean corner error.

    Args:
      method: a :class:`~sand_jax.evaluation.eval_points.Method`.
      records: homography-related records.
      keypoints: optional ``(k1 (K1, 2), k2 (K2, 2))`` per record, instead of detecting them.
      max_keypoints: corners detected per image when ``keypoints`` is None.
      mma_thresholds: ``(T,)`` MMA thresholds in pixels.
      homography_thresholds: ``(U,)`` corner-error thresholds in pixels.
      ransac_threshold: RANSAC inlier threshold in pixels.

    Returns:
      ``{'mma_thresholds', 'mma', 'homography_thresholds', 'homography_accuracy',
      'mean_matches', 'corner_errors'}`` (percentages; ``mma`` per D2-Net, a pair without
      matches scoring 0; a failed estimate has corner error inf).
    """
    check_records(records)
    if keypoints is not None and len(keypoints) != len(records):
        raise ValueError(
            f"keypoint_matching: {len(records)} records but {len(keypoints)} keypoint pairs"
        )
    errors, corner, counts = [], [], []
    for i, r in enumerate(records):
        h_gt = fit_homography(r)
        im1, im2 = np.asarray(r.image1), np.asarray(r.image2)
        k1, k2 = (
            keypoints[i] if keypoints is not None
            else (detect_keypoints(im1, max_keypoints=max_keypoints),
                  detect_keypoints(im2, max_keypoints=max_keypoints))
        )
        v1, ok1 = method.describe(im1, k1)
        v2, ok2 = method.describe(im2, k2)
        k1, v1 = k1[ok1], v1[ok1]
        k2, v2 = k2[ok2], v2[ok2]
        pairs = mutual_nearest_neighbours(v1, v2, binary=method.binary)
        p1, p2 = k1[pairs[:, 0]].astype(np.float64), k2[pairs[:, 1]].astype(np.float64)
        if pairs.shape[0]:
            errors.append(np.linalg.norm(apply_homography(h_gt, p1) - p2, axis=1))
        else:
            errors.append(np.zeros((0,)))
        counts.append(pairs.shape[0])
        h_est = None
        if pairs.shape[0] >= 4:
            cv2.setRNGSeed(0)
            h_est, _ = cv2.findHomography(p1, p2, cv2.RANSAC, float(ransac_threshold))
        corner.append(metrics.homography_corner_error(h_est, h_gt, im1.shape[:2]))
    corner = np.asarray(corner)
    return {
        "mma_thresholds": [float(t) for t in mma_thresholds],
        "mma": metrics.mean_matching_accuracy(errors, mma_thresholds).tolist(),
        "homography_thresholds": [float(t) for t in homography_thresholds],
        "homography_accuracy": metrics.homography_accuracy(corner, homography_thresholds).tolist(),
        "mean_matches": float(np.mean(counts)),
        "corner_errors": [float(c) for c in corner],
    }
