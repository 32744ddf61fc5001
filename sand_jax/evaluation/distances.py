"""Descriptor distance distributions of table 1 of Spencer et al., "Scale-Adaptive Neural Dense
Features", CVPR 2019: the mean positive distance mu+, the mean negative distance mu- and the AUC
(the probability that a negative is farther than its own positive) per negative strategy.

:func:`collect_distances` scores one method at the shared points of
:func:`sand_jax.evaluation.eval_points.draw_points`; :func:`summarize_distances` turns the pooled distances
into a table row (:func:`sand_jax.evaluation.metrics.distance_stats`); :func:`distance_table` does both for
several methods on the very same points, and :func:`evaluate_distances` for one network.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from sand_jax.evaluation import metrics
from sand_jax.data.record import PairRecord
from sand_jax.evaluation.eval_points import DEFAULT_STRATEGIES, DenseModel, EvalPoints, Method, draw_points

__all__ = [
    "Distances",
    "collect_distances",
    "distance_table",
    "evaluate_distances",
    "summarize_distances",
]


class Distances(NamedTuple):
    """Pooled distances of one method over all records.

    Attributes:
      positive: ``(N,)`` distance of each positive pair.
      positive_valid: ``(N,)`` both descriptors exist.
      negative: strategy name -> ``(N, n)`` distances from ``c1`` to the negatives.
      negative_valid: strategy name -> ``(N, n)`` all three descriptors exist.
      binary: Hamming distances (bits) if True, Euclidean otherwise.
    """

    positive: np.ndarray
    positive_valid: np.ndarray
    negative: dict[str, np.ndarray]
    negative_valid: dict[str, np.ndarray]
    binary: bool


def _distance(a: np.ndarray, b: np.ndarray, binary: bool) -> np.ndarray:
    return metrics.hamming(a, b).astype(np.float64) if binary else metrics.euclidean(a, b)


def collect_distances(
    method: Method, records: Sequence[PairRecord], points: Sequence[EvalPoints]
) -> Distances:
    """Distances of ``method`` at the shared ``points``.

    Args:
      method: a :class:`~sand_jax.evaluation.eval_points.Method`.
      records: the records the points were drawn for.
      points: one :class:`~sand_jax.evaluation.eval_points.EvalPoints` per record (from
        :func:`~sand_jax.evaluation.eval_points.draw_points`).

    Returns:
      :class:`Distances` pooled over the records: ``(N,)`` positives and ``(N, n)`` negatives per
      strategy, ``N`` the total number of positives.
    """
    if len(points) != len(records):
        raise ValueError(
            f"collect_distances: {len(records)} records but {len(points)} point sets"
        )
    names = list(points[0].negatives) if points else []
    pos, pos_ok = [], []
    neg = {n: [] for n in names}
    neg_ok = {n: [] for n in names}
    for r, p in zip(records, points):
        n_pos = p.c1.shape[0]
        v1, ok1 = method.describe(np.asarray(r.image1), p.c1)
        all2 = np.concatenate([p.c2] + [p.negatives[n].reshape(-1, 2) for n in names], axis=0)
        v2, ok2 = method.describe(np.asarray(r.image2), all2)
        pos.append(_distance(v1, v2[:n_pos], method.binary))
        pos_ok.append(ok1 & ok2[:n_pos])
        start = n_pos
        for n in names:
            k = p.negatives[n].shape[1]
            vn = v2[start : start + n_pos * k].reshape(n_pos, k, -1)
            okn = ok2[start : start + n_pos * k].reshape(n_pos, k)
            start += n_pos * k
            neg[n].append(_distance(v1[:, None, :], vn, method.binary))
            neg_ok[n].append(okn & pos_ok[-1][:, None])
    cat = lambda xs: np.concatenate(xs, axis=0)  # noqa: E731
    return Distances(
        cat(pos), cat(pos_ok), {n: cat(neg[n]) for n in names},
        {n: cat(neg_ok[n]) for n in names}, method.binary,
    )


def summarize_distances(d: Distances) -> dict[str, Any]:
    """Table-1 row: ``mu_pos``, ``<strategy>_mu_neg``, ``<strategy>_auc`` (percent), counts.

    Args:
      d: pooled distances (:func:`collect_distances`).

    Returns:
      ``{'mu_pos', 'n_pos'}`` and, per strategy, ``'<strategy>_mu_neg'``, ``'<strategy>_auc'``,
      ``'<strategy>_n_neg'``. For binary descriptors the mu entries are None: Hamming bits are
      not comparable with Euclidean distances (the paper reports ORB's AUC only).
    """
    row: dict[str, Any] = {}
    ok = d.positive_valid
    row["mu_pos"] = None if d.binary or not ok.any() else float(d.positive[ok].mean())
    row["n_pos"] = int(ok.sum())
    for name in d.negative:
        s = metrics.distance_stats(d.positive, d.negative[name], mask=d.negative_valid[name])
        row[f"{name}_mu_neg"] = None if d.binary else s.mu_neg
        row[f"{name}_auc"] = s.auc
        row[f"{name}_n_neg"] = s.n_neg
    return row


def distance_table(
    methods: Sequence[Method] | Mapping[str, Method],
    records: Sequence[PairRecord],
    *,
    key: jax.Array,
    n_negatives: int = 10,
    strategies: Mapping[str, tuple[float, float]] = DEFAULT_STRATEGIES,
) -> dict[str, dict[str, Any]]:
    """Table-1 rows for several methods on the very same points and negatives.

    Args:
      methods: methods (labelled by ``.name``) or a mapping label -> method.
      records: held-out records.
      key: PRNG key for the negatives (the same key gives the same table).
      n_negatives: negatives per positive and strategy.
      strategies: name -> annulus ``(alpha, beta)``.

    Returns:
      label -> row (see :func:`summarize_distances`), in the order given.
    """
    if not isinstance(methods, Mapping):
        methods = {m.name: m for m in methods}
    points = draw_points(key, records, n_negatives=n_negatives, strategies=strategies)
    return {
        label: summarize_distances(collect_distances(m, records, points))
        for label, m in methods.items()
    }


def evaluate_distances(
    dense_fn: Callable[[np.ndarray], Any],
    records: Sequence[PairRecord],
    *,
    key: jax.Array,
    n_negatives: int = 10,
    strategies: Mapping[str, tuple[float, float]] = DEFAULT_STRATEGIES,
) -> dict[str, Any]:
    """Table-1 metrics of one network, for held-out evaluation (e.g. at the end of training).

    Args:
      dense_fn: ``image (H, W, 3) -> (H, W, C)`` dense descriptors.
      records: held-out ``PairRecord`` s.
      key: PRNG key of the negatives.
      n_negatives: negatives per positive and strategy.
      strategies: name -> annulus; default global ``(0, inf)`` and local ``(0, 25)``.

    Returns:
      ``{'mu_pos', 'global_mu_neg', 'global_auc', 'local_mu_neg', 'local_auc', 'n_pos',
      'global_n_neg', 'local_n_neg'}`` (AUC in percent).
    """
    return distance_table(
        {"model": DenseModel(dense_fn)}, records, key=key, n_negatives=n_negatives,
        strategies=strategies,
    )["model"]
