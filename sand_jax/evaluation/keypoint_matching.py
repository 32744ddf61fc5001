"""Keypoint matching on homography-related pairs: mean matching accuracy and homography accuracy.

The protocol of Dusmanu et al., "D2-Net", CVPR 2019 (on HPatches), with the detector held fixed so
that only the descriptors differ: the same Shi-Tomasi corners (:func:`detect_keypoints`) are given
to every method, matched by mutual nearest neighbours of the method's descriptors
(:func:`mutual_nearest_neighbours`), and a match is correct at ``t`` px when the ground-truth
homography (:func:`fit_homography`) maps its first keypoint within ``t`` px of the second (MMA).
The homography estimated from the matches by RANSAC is scored by its mean corner error, as in
DeTone et al., "SuperPoint", CVPR Workshops 2018 (:func:`sand_jax.evaluation.metrics.homography_corner_error`).

The pieces are public for pairs whose homography is known rather than fitted to a record (HPatches
sequences, a user's pairs list): :func:`homography_matching` scores one reference image against
several targets, describing the reference once, and :func:`summarize_scores` turns the per-pair
:class:`PairScore` into the table's numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np

from sand_jax.evaluation import metrics
from sand_jax.evaluation.baselines import to_gray_uint8
from sand_jax.data.record import PairRecord
from sand_jax.evaluation.eval_points import Method, check_records
from sand_jax.geometry import apply_homography
from sand_jax.evaluation.neighbours import nearest_neighbours

__all__ = [
    "DETECTORS",
    "PairScore",
    "detect_keypoints",
    "fit_homography",
    "homography_matching",
    "score_keypoint_matching",
    "mutual_nearest_neighbours",
    "score_matches",
    "summarize_scores",
]

DETECTORS = ("shi-tomasi", "sift", "orb")


def detect_keypoints(
    image: np.ndarray, *, max_keypoints: int = 500, min_distance: float = 3.0,
    detector: str = "shi-tomasi",
) -> np.ndarray:
    """Keypoints of one image, the same for every method, so the comparison is of descriptors only.

    ``detector``:

    * ``'shi-tomasi'`` (default): ``cv2.goodFeaturesToTrack`` corners, quality 0.01, at least
      ``min_distance`` px apart, strongest first;
    * ``'sift'``: the locations of OpenCV's SIFT keypoints (``cv2.SIFT_create(nfeatures)``; a
      location found at several orientations or scales counts once);
    * ``'orb'``: the locations of ORB's oriented FAST keypoints (the parameters of
      :func:`sand_jax.matching.detect_orb`), each once.

    SIFT and ORB locations are ordered by response, then ``y``, then ``x`` (OpenCV's order of
    equal responses varies with its threads).

    Args:
      image: ``(H, W, 3)``, ``(H, W, 1)`` or ``(H, W)``, float in [0, 1] or uint8.
      max_keypoints: at most this many keypoints, >= 1.
      min_distance: minimum distance in pixels between two Shi-Tomasi corners.
      detector: one of :data:`DETECTORS`.

    Returns:
      ``(K, 2)`` float32 (x, y), ``K <= max_keypoints``.
    """
    if detector not in DETECTORS:
        raise ValueError(f"detect_keypoints: detector must be one of {DETECTORS}, got {detector!r}")
    if isinstance(max_keypoints, bool) or not int(max_keypoints) >= 1:
        raise ValueError(f"detect_keypoints: max_keypoints must be >= 1, got {max_keypoints!r}")
    gray = to_gray_uint8(np.asarray(image))
    if detector == "shi-tomasi":
        corners = cv2.goodFeaturesToTrack(
            gray, maxCorners=int(max_keypoints), qualityLevel=0.01, minDistance=float(min_distance)
        )
        if corners is None:
            return np.zeros((0, 2), np.float32)
        return corners.reshape(-1, 2).astype(np.float32)
    if detector == "sift":
        found = cv2.SIFT_create(nfeatures=int(max_keypoints)).detect(gray, None)
    else:
        found = cv2.ORB_create(nfeatures=int(max_keypoints), scaleFactor=1.2, nlevels=8,
                               edgeThreshold=19, fastThreshold=20, patchSize=31).detect(gray, None)
    if not found:
        return np.zeros((0, 2), np.float32)
    pts = np.array([k.pt for k in found], np.float32)
    response = np.array([k.response for k in found], np.float64)
    order = np.lexsort((pts[:, 0], pts[:, 1], -response))
    pts = pts[order]
    _, first = np.unique(pts, axis=0, return_index=True)  # one row per location, the strongest
    return pts[np.sort(first)][: int(max_keypoints)]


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


class PairScore(NamedTuple):
    """Keypoint matching of one pair under its ground-truth homography.

    Attributes:
      errors: ``(M,)`` float64 reprojection error ``||H p1 - p2||`` of each match, px.
      corner_error: mean corner error of the RANSAC estimate, px (``inf`` without one).
      n_matches: ``M``.
    """

    errors: np.ndarray
    corner_error: float
    n_matches: int


def score_matches(
    p1: np.ndarray, p2: np.ndarray, h_gt: np.ndarray, image1_hw: tuple[int, int], *,
    ransac_threshold: float = 3.0,
) -> PairScore:
    """Scores matched points ``p1 (M, 2)`` (image 1) and ``p2 (M, 2)`` (image 2) under the true
    homography ``h_gt (3, 3)``: each match's reprojection error, and the mean corner error
    (:func:`sand_jax.evaluation.metrics.homography_corner_error`, corners of ``image1_hw``) of
    ``cv2.findHomography`` (RANSAC, ``ransac_threshold`` px, OpenCV's RNG seeded 0) on at least
    4 matches (``inf`` with fewer or without an estimate)."""
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    p2 = np.asarray(p2, np.float64).reshape(-1, 2)
    if p1.shape != p2.shape:
        raise ValueError(f"score_matches: p1 and p2 must both be (M, 2), got {p1.shape} and {p2.shape}")
    if not ransac_threshold > 0:
        raise ValueError(f"score_matches: ransac_threshold must be > 0, got {ransac_threshold}")
    errors = (np.linalg.norm(apply_homography(h_gt, p1) - p2, axis=1) if p1.shape[0]
              else np.zeros((0,)))
    h_est = None
    if p1.shape[0] >= 4:
        cv2.setRNGSeed(0)
        h_est, _ = cv2.findHomography(p1, p2, cv2.RANSAC, float(ransac_threshold))
    corner = metrics.homography_corner_error(h_est, h_gt, tuple(image1_hw))
    return PairScore(errors, corner, int(p1.shape[0]))


def _describe(method: Method, image: np.ndarray, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints ``method`` can describe and their descriptors."""
    k = np.asarray(keypoints, np.float32).reshape(-1, 2)
    v, ok = method.describe(image, k)
    return k[ok], np.asarray(v)[ok]


def homography_matching(
    method: Method,
    image1: np.ndarray,
    keypoints1: np.ndarray,
    targets: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    *,
    ransac_threshold: float = 3.0,
) -> list[PairScore]:
    """Mutual-nearest-neighbour matching of one reference image against targets related to it
    by known homographies (an HPatches sequence: image 1 against images 2..6).

    The reference is described once; per target, its keypoints' descriptors, mutual nearest
    neighbours (:func:`mutual_nearest_neighbours`, Hamming for binary methods) and
    :func:`score_matches`. Keypoints a method cannot describe are dropped.

    Args:
      method: a :class:`~sand_jax.evaluation.eval_points.Method`.
      image1: ``(H1, W1, 3)`` reference image.
      keypoints1: ``(K1, 2)`` (x, y) keypoints of ``image1``.
      targets: ``(image2 (H2, W2, 3), keypoints2 (K2, 2), h (3, 3))`` per target, ``h``
        mapping ``image1`` pixels to ``image2`` pixels.
      ransac_threshold: RANSAC inlier threshold in pixels.

    Returns:
      One :class:`PairScore` per target.
    """
    image1 = np.asarray(image1)
    k1, v1 = _describe(method, image1, keypoints1)
    scores = []
    for image2, keypoints2, h_gt in targets:
        k2, v2 = _describe(method, np.asarray(image2), keypoints2)
        if len(v1) and len(v2):
            pairs = mutual_nearest_neighbours(v1, v2, binary=method.binary)
        else:
            pairs = np.zeros((0, 2), np.int64)
        scores.append(score_matches(k1[pairs[:, 0]], k2[pairs[:, 1]], h_gt, image1.shape[:2],
                                    ransac_threshold=ransac_threshold))
    return scores


def summarize_scores(
    scores: Sequence[PairScore],
    *,
    mma_thresholds: Sequence[float] = metrics.MMA_THRESHOLDS,
    homography_thresholds: Sequence[float] = metrics.HOMOGRAPHY_THRESHOLDS,
) -> dict[str, Any]:
    """The numbers of a set of pairs: ``{'mma_thresholds', 'mma' ((T,) %, per D2-Net: the
    per-pair share of matches within ``t`` px, averaged over pairs, a pair without matches
    scoring 0), 'homography_thresholds', 'homography_accuracy' ((U,) % of pairs whose corner
    error is <= ``u``), 'mean_matches', 'corner_errors' ((P,) px)}``."""
    if not scores:
        raise ValueError("summarize_scores: needs at least one pair")
    corner = np.asarray([s.corner_error for s in scores], np.float64)
    return {
        "mma_thresholds": [float(t) for t in mma_thresholds],
        "mma": metrics.mean_matching_accuracy([s.errors for s in scores], mma_thresholds).tolist(),
        "homography_thresholds": [float(t) for t in homography_thresholds],
        "homography_accuracy": metrics.homography_accuracy(corner, homography_thresholds).tolist(),
        "mean_matches": float(np.mean([s.n_matches for s in scores])),
        "corner_errors": [float(c) for c in corner],
    }


def score_keypoint_matching(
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
    on the matches gives the estimate scored by its mean corner error
    (:func:`homography_matching`, :func:`summarize_scores`).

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
            f"score_keypoint_matching: {len(records)} records but {len(keypoints)} keypoint pairs"
        )
    scores = []
    for i, r in enumerate(records):
        h_gt = fit_homography(r)
        im1, im2 = np.asarray(r.image1), np.asarray(r.image2)
        k1, k2 = (
            keypoints[i] if keypoints is not None
            else (detect_keypoints(im1, max_keypoints=max_keypoints),
                  detect_keypoints(im2, max_keypoints=max_keypoints))
        )
        scores += homography_matching(method, im1, k1, [(im2, k2, h_gt)],
                                      ransac_threshold=ransac_threshold)
    return summarize_scores(scores, mma_thresholds=mma_thresholds,
                            homography_thresholds=homography_thresholds)
