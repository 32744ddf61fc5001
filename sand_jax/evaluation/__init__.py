"""Held-out evaluation of dense descriptors: distance distributions (paper table 1), dense
nearest-neighbour matching (PCK) and keypoint matching (MMA, homography accuracy).

This package is the public home of the evaluation; each job lives in its own module of it and
is re-exported here unchanged:

- :mod:`.eval_points`: the method protocol (:class:`Method`, :class:`DenseModel`) and the
  shared points every method is scored on (:class:`EvalPoints`, :func:`draw_points`);
- :mod:`.distances`: table-1 distance distributions (:func:`distance_table`,
  :func:`evaluate_distances`, ...);
- :mod:`.neighbours`: exact nearest-neighbour search in bounded memory;
- :mod:`.dense_matching`: PCK of dense nearest-neighbour matching;
- :mod:`.keypoint_matching`: keypoint MMA and homography accuracy;
- :mod:`.metrics`, :mod:`.baselines`: the metrics; the ORB / SIFT / patch baselines;
- :mod:`.protocol`: the held-out protocol (seed, sets, a run's dense function); its names are
  not re-exported here: ``sand_jax.evaluation.protocol``.

The scoring functions are named for what they do (:func:`score_dense_matching`,
:func:`score_keypoint_matching`), so that ``sand_jax.evaluation.dense_matching`` and
``sand_jax.evaluation.keypoint_matching`` are always the modules.

A *method* is anything with the descriptor protocol of :mod:`sand_jax.evaluation.baselines`:
``describe(image, points) -> (values (M, D), valid (M,))``, ``dense(image) -> (values (H, W, D),
valid (H, W))``, a ``binary`` flag (packed bits, Hamming distance; else floats, Euclidean) and a
``name``. :class:`DenseModel` wraps a network (any ``image -> dense`` function) in it.

Fairness: :func:`draw_points` draws the positives' negatives once, from a fixed key, with the
project's miner (:func:`sand_jax.mining.mine`); every method is then evaluated on exactly these
points (:func:`distance_table`), and dense matching uses the same ground-truth points and the same
candidate pixels for all methods.

Memory: every descriptor-distance computation is chunked (``max_elements`` floats per chunk), so a
500 x 741 image never materialises an all-pairs matrix; the dense descriptor maps themselves
(``H x W x D``) are held once per image.
"""

from __future__ import annotations

from sand_jax.evaluation.dense_matching import score_dense_matching
from sand_jax.evaluation.distances import (
    Distances,
    collect_distances,
    distance_table,
    evaluate_distances,
    summarize_distances,
)
from sand_jax.evaluation.eval_points import DEFAULT_STRATEGIES, DenseModel, EvalPoints, Method, draw_points
from sand_jax.evaluation.keypoint_matching import (
    detect_keypoints,
    fit_homography,
    score_keypoint_matching,
    mutual_nearest_neighbours,
)
# DEFAULT_MAX_ELEMENTS is importable from here but not public (outside __all__).
from sand_jax.evaluation.neighbours import (
    DEFAULT_MAX_ELEMENTS,  # noqa: F401
    nearest_in_window,
    nearest_neighbours,
)

__all__ = [
    "DEFAULT_STRATEGIES",
    "DenseModel",
    "Distances",
    "EvalPoints",
    "Method",
    "collect_distances",
    "detect_keypoints",
    "distance_table",
    "draw_points",
    "evaluate_distances",
    "fit_homography",
    "mutual_nearest_neighbours",
    "nearest_in_window",
    "nearest_neighbours",
    "score_dense_matching",
    "score_keypoint_matching",
    "summarize_distances",
]
