"""Dense nearest-neighbour matching of ground-truth points, scored by PCK.

Each ground-truth point of image 1 is matched by its descriptor alone to the most similar pixel of
image 2, with no detector, ratio test or geometric check, so the score measures the descriptors:
the percentage of correct keypoints (PCK, the fraction of matches within ``t`` px of the truth,
as in Choy et al., "Universal Correspondence Network", NIPS 2016). Two searches mirror the two
negative strategies of table 1 of Spencer et al., CVPR 2019: over the whole image (``global``) and
within a radius of the true match (``local``). Every method sees the same ground-truth points and
the same candidate pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sand_jax.evaluation import metrics
from sand_jax.data.record import PairRecord
from sand_jax.evaluation.eval_points import Method, check_records
from sand_jax.evaluation.neighbours import DEFAULT_MAX_ELEMENTS, nearest_in_window, nearest_neighbours

__all__ = ["score_dense_matching"]


def _pixel_of(index: np.ndarray, w: int) -> np.ndarray:
    """Flat pixel indices ``(N,)`` -> ``(N, 2)`` float32 (x, y); NaN rows for index -1."""
    pts = np.stack([index % w, index // w], axis=1).astype(np.float32)
    return np.where((index >= 0)[:, None], pts, np.nan)


def _errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``(N,)`` distances between ``(N, 2)`` points; inf where the prediction is missing."""
    e = np.linalg.norm(np.asarray(pred, np.float64) - gt, axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def score_dense_matching(
    method: Method,
    records: Sequence[PairRecord],
    *,
    radius: float = 25.0,
    thresholds: Sequence[float] = metrics.PCK_THRESHOLDS,
    max_queries: int | None = None,
    seed: int = 0,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> dict[str, Any]:
    """PCK of dense nearest-neighbour matching of ground-truth points.

    For every valid ground-truth point ``c1`` of image 1, its descriptor is compared with the
    descriptors of image 2 (a) at every pixel (``global``) and (b) at the pixels within
    ``radius`` of the true match ``c2`` (``local``, the matching analogue of the local negatives);
    the error is the distance from the chosen pixel to ``c2``. A point the method cannot describe
    scores ``inf`` (never correct).

    Args:
      method: a :class:`~sand_jax.evaluation.eval_points.Method`.
      records: held-out records.
      radius: local search radius in pixels.
      thresholds: ``(T,)`` PCK thresholds in pixels.
      max_queries: at most this many ground-truth points per record (a fixed random subset
        from ``np.random.default_rng([seed, record index])``, the same for every method).
      seed: seed of that subset.
      max_elements: memory bound per distance chunk.

    Returns:
      ``{'thresholds', 'global_pck', 'local_pck'}`` (lists of ``T``, percent) and ``n`` (points
      used).
    """
    check_records(records)
    glob, loc = [], []
    for i, r in enumerate(records):
        m = np.asarray(r.matches, np.float64)[np.asarray(r.valid, bool)]
        if max_queries is not None and m.shape[0] > max_queries:
            rng = np.random.default_rng([seed, i])
            m = m[np.sort(rng.choice(m.shape[0], size=max_queries, replace=False))]
        c1, c2 = m[:, :2], m[:, 2:]
        q, q_ok = method.describe(np.asarray(r.image1), c1.astype(np.float32))
        dense2, ok2 = method.dense(np.asarray(r.image2))
        h, w = dense2.shape[:2]
        idx, _ = nearest_neighbours(
            q, dense2.reshape(h * w, -1), binary=method.binary, candidate_valid=ok2.reshape(-1),
            max_elements=max_elements,
        )
        e_glob = _errors(_pixel_of(idx, w), c2)
        pts, _ = nearest_in_window(
            q, dense2, c2, radius, binary=method.binary, dense_valid=ok2, max_elements=max_elements
        )
        e_loc = _errors(pts, c2)
        glob.append(np.where(q_ok, e_glob, np.inf))
        loc.append(np.where(q_ok, e_loc, np.inf))
    e_glob, e_loc = np.concatenate(glob), np.concatenate(loc)
    return {
        "thresholds": [float(t) for t in thresholds],
        "global_pck": metrics.pck(e_glob, thresholds).tolist(),
        "local_pck": metrics.pck(e_loc, thresholds).tolist(),
        "n": int(e_glob.size),
    }
