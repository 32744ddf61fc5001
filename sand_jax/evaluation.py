"""Held-out evaluation of dense descriptors: distance distributions (paper table 1), dense
nearest-neighbour matching (PCK) and keypoint matching (MMA, homography accuracy).

A *method* is anything with the descriptor protocol of :mod:`sand_jax.baselines`:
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

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol

import cv2
import jax
import numpy as np

from sand_jax import metrics, mining
from sand_jax.baselines import bilinear, to_gray_uint8
from sand_jax.data.record import PairRecord

__all__ = [
    "DEFAULT_STRATEGIES",
    "DenseModel",
    "Distances",
    "EvalPoints",
    "Method",
    "collect_distances",
    "dense_matching",
    "detect_keypoints",
    "distance_table",
    "draw_points",
    "evaluate_distances",
    "fit_homography",
    "keypoint_matching",
    "mutual_nearest_neighbours",
    "nearest_in_window",
    "nearest_neighbours",
    "summarize_distances",
]

# Paper table 1: global (0, inf) and local (0, 25 px) negatives.
DEFAULT_STRATEGIES: dict[str, tuple[float, float]] = {"global": (0.0, math.inf), "local": (0.0, 25.0)}
DEFAULT_MAX_ELEMENTS = 1 << 24  # 16 M floats (64 MiB) per distance chunk


class Method(Protocol):
    name: str
    binary: bool

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclasses.dataclass(frozen=True)
class DenseModel:
    """A dense descriptor network as a method.

    Attributes:
      dense_fn: ``image (H, W, 3) float in [0, 1] -> (H, W, C)`` descriptors (e.g.
        ``lambda im: sand_jax.features(variables, im)``).
      name: row label.
    """

    dense_fn: Callable[[np.ndarray], Any]
    name: str = "model"
    binary: bool = False

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(self.dense_fn(image), np.float32)
        if d.ndim != 3 or d.shape[:2] != np.asarray(image).shape[:2]:
            raise ValueError(
                f"{self.name}: dense_fn must return (H, W, C) for an image of shape "
                f"{np.asarray(image).shape}, got {d.shape}"
            )
        return d, np.ones(d.shape[:2], bool)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, _ = self.dense(image)
        # numpy twin of sand_jax.sample (same clamping): no per-shape compilation per call.
        values = bilinear(d, np.asarray(points, np.float32))
        return values, np.ones(values.shape[0], bool)


# ---------------------------------------------------------------------- shared evaluation points


class EvalPoints(NamedTuple):
    """The points of one record every method is evaluated on.

    Attributes:
      c1: ``(N, 2)`` valid positives in image 1.
      c2: ``(N, 2)`` their matches in image 2.
      negatives: strategy name -> ``(N, n, 2)`` negatives in image 2 around ``c2``.
    """

    c1: np.ndarray
    c2: np.ndarray
    negatives: dict[str, np.ndarray]


def _check_records(records: Sequence[PairRecord]) -> None:
    if len(records) == 0:
        raise ValueError("evaluation needs at least one record")
    for i, r in enumerate(records):
        m = np.asarray(r.matches)
        if m.ndim != 2 or m.shape[1] != 4 or np.asarray(r.valid).shape != (m.shape[0],):
            raise ValueError(
                f"record {i}: matches must be (N, 4) with valid (N,), got {m.shape} and "
                f"{np.asarray(r.valid).shape}"
            )
        if np.asarray(r.image1).ndim != 3 or np.asarray(r.image2).ndim != 3:
            raise ValueError(
                f"record {i}: images must be (H, W, 3), got {np.asarray(r.image1).shape} and "
                f"{np.asarray(r.image2).shape}"
            )


# One compiled program per (N, image size): far cheaper than the miner's op-by-op dispatch.
_mine = jax.jit(mining.mine, static_argnames=("image_hw", "strategies", "n", "proposals"))


def draw_points(
    key: jax.Array,
    records: Sequence[PairRecord],
    *,
    n_negatives: int = 10,
    strategies: Mapping[str, tuple[float, float]] = DEFAULT_STRATEGIES,
) -> list[EvalPoints]:
    """Negatives for every valid positive of every record, from one fixed key.

    Record ``i`` uses ``jax.random.fold_in(key, i)``, split over the strategies by
    :func:`sand_jax.mining.mine`, so the draw does not depend on the methods evaluated.

    Args:
      key: PRNG key (``jax.random.key``).
      records: ``PairRecord`` s; padding rows (``valid`` False) are dropped.
      n_negatives: negatives per positive and strategy.
      strategies: name -> ``(alpha, beta)`` annulus in pixels around the true match.

    Returns:
      One :class:`EvalPoints` per record.
    """
    _check_records(records)
    names = list(strategies)
    out = []
    for i, r in enumerate(records):
        m = np.asarray(r.matches, np.float32)[np.asarray(r.valid, bool)]
        c1, c2 = m[:, :2], m[:, 2:]
        hw = np.asarray(r.image2).shape[:2]
        if c2.shape[0] == 0:
            negs = {n: np.zeros((0, n_negatives, 2), np.float32) for n in names}
        else:
            # Padded to a bucket size (a function of N only) so that records with different
            # numbers of positives share one compiled miner; the padding rows are discarded.
            bucket = max(256, 1 << (c2.shape[0] - 1).bit_length())
            padded = np.zeros((bucket, 2), np.float32)
            padded[: c2.shape[0]] = c2
            drawn = np.asarray(
                _mine(
                    jax.random.fold_in(key, i), padded, tuple(hw),
                    tuple((float(a), float(b)) for a, b in (strategies[n] for n in names)),
                    n=int(n_negatives),
                )
            )[:, : c2.shape[0]]
            negs = {n: drawn[s] for s, n in enumerate(names)}
        out.append(EvalPoints(c1, c2, negs))
    return out


# ----------------------------------------------------------------------- distance distributions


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
    """Distances of ``method`` at the shared ``points`` (from :func:`draw_points`)."""
    if len(points) != len(records):
        raise ValueError(f"{len(records)} records but {len(points)} point sets")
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

    For binary descriptors the mu entries are None: Hamming bits are not comparable with
    Euclidean distances (the paper reports ORB's AUC only).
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


# ---------------------------------------------------------------------------- nearest neighbours


def _as_float(values: np.ndarray, binary: bool) -> np.ndarray:
    """Binary descriptors become 0/1 floats: their squared Euclidean distance is the Hamming one."""
    values = np.asarray(values)
    if binary:
        return np.unpackbits(values, axis=-1).astype(np.float32)
    return values.astype(np.float32)


def nearest_neighbours(
    queries: np.ndarray,
    candidates: np.ndarray,
    *,
    binary: bool = False,
    candidate_valid: np.ndarray | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Exhaustive nearest neighbour of each query among the candidates, in chunks of queries.

    Args:
      queries: ``(N, D)`` descriptors (packed uint8 when ``binary``).
      candidates: ``(M, D)`` descriptors.
      binary: Hamming distance on packed bits instead of Euclidean.
      candidate_valid: optional ``(M,)`` bool; invalid candidates are never chosen.
      max_elements: at most about this many floats (distances, or converted candidates) are
        held at once.

    Returns:
      ``(index (N,) int64, distance (N,) float64)``: Euclidean distance, or Hamming bits when
      ``binary``; index -1 and distance inf when no candidate is valid. Ties go to the lowest
      index.
    """
    q = np.asarray(queries)
    c = np.asarray(candidates)
    if q.ndim != 2 or c.ndim != 2 or q.shape[1] != c.shape[1]:
        raise ValueError(
            f"nearest_neighbours: queries (N, D) and candidates (M, D) must share D, got "
            f"{q.shape} and {c.shape}"
        )
    m = c.shape[0]
    ok = np.ones(m, bool) if candidate_valid is None else np.asarray(candidate_valid, bool)
    if ok.shape != (m,):
        raise ValueError(f"nearest_neighbours: candidate_valid must be ({m},), got {ok.shape}")
    index = np.full(q.shape[0], -1, np.int64)
    if m == 0 or not ok.any() or q.shape[0] == 0:
        return index, np.full(q.shape[0], np.inf)
    qf = _as_float(q, binary)
    dim = qf.shape[1]
    # Candidates in blocks (converted to floats block by block: packed bits expand 32x), queries
    # in blocks, so that no more than about max_elements floats are held for either.
    cols = max(1, min(m, int(max_elements) // dim))
    rows = max(1, int(max_elements) // cols)
    best = np.full(q.shape[0], np.inf, np.float32)
    for c0 in range(0, m, cols):
        cf = _as_float(c[c0 : c0 + cols], binary)
        cn = np.where(ok[c0 : c0 + cols], np.einsum("md,md->m", cf, cf), np.inf).astype(np.float32)
        for s in range(0, q.shape[0], rows):
            # ||q - c||^2 - ||q||^2: the query's own norm does not change its argmin.
            d2 = cn[None, :] - 2.0 * (qf[s : s + rows] @ cf.T)
            j = np.argmin(d2, axis=1)
            v = d2[np.arange(j.size), j]
            better = v < best[s : s + rows]  # strict: ties keep the lower index
            best[s : s + rows] = np.where(better, v, best[s : s + rows])
            index[s : s + rows] = np.where(better, c0 + j, index[s : s + rows])
    # The winners' distances, computed directly (the expansion loses precision near zero).
    exact = np.sum((qf - _as_float(c[index], binary)) ** 2, axis=1, dtype=np.float64)
    dist = exact if binary else np.sqrt(exact)
    return index, dist


def _disc_offsets(radius: float) -> np.ndarray:
    r = int(math.floor(radius))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dx**2 + dy**2 <= radius**2
    return np.stack([dx[keep], dy[keep]], axis=1)  # (K, 2) integer (dx, dy)


def nearest_in_window(
    queries: np.ndarray,
    dense: np.ndarray,
    centres: np.ndarray,
    radius: float,
    *,
    binary: bool = False,
    dense_valid: np.ndarray | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour of each query among the pixels within ``radius`` of its centre.

    The candidates of query ``i`` are the pixel centres ``p`` inside the image with
    ``||p - round(centres[i])|| <= radius``.

    Args:
      queries: ``(N, D)`` descriptors.
      dense: ``(H, W, D)`` descriptor map of the searched image.
      centres: ``(N, 2)`` window centres ``(x, y)``.
      radius: window radius in pixels (>= 0).
      binary: Hamming distance on packed bits.
      dense_valid: optional ``(H, W)`` bool; invalid pixels are never chosen.
      max_elements: memory bound in floats per chunk of queries.

    Returns:
      ``(points (N, 2) float32, distance (N,) float64)``: the chosen pixel (NaN and inf when the
      window holds no valid pixel).
    """
    q = np.asarray(queries)
    dense = np.asarray(dense)
    centres = np.asarray(centres, np.float64)
    if dense.ndim != 3 or q.ndim != 2 or q.shape[1] != dense.shape[2]:
        raise ValueError(
            f"nearest_in_window: queries (N, D) and dense (H, W, D) must share D, got {q.shape} "
            f"and {dense.shape}"
        )
    if centres.shape != (q.shape[0], 2):
        raise ValueError(f"nearest_in_window: centres must be ({q.shape[0]}, 2), got {centres.shape}")
    if not radius >= 0:
        raise ValueError(f"nearest_in_window: radius must be >= 0, got {radius}")
    h, w, _ = dense.shape
    flat = dense.reshape(h * w, -1)  # converted per chunk: packed bits expand 32x
    qf = _as_float(q, binary)
    ok = np.ones(h * w, bool) if dense_valid is None else np.asarray(dense_valid, bool).reshape(-1)
    if ok.shape != (h * w,):
        raise ValueError(f"nearest_in_window: dense_valid must be ({h}, {w})")
    offsets = _disc_offsets(float(radius))
    k, dim = offsets.shape[0], qf.shape[1]
    points = np.full((q.shape[0], 2), np.nan, np.float32)
    dist = np.full(q.shape[0], np.inf)
    rows = max(1, int(max_elements) // (k * dim))
    base = np.rint(centres).astype(np.int64)
    for s in range(0, q.shape[0], rows):
        cand = base[s : s + rows, None, :] + offsets[None]  # (n, K, 2)
        inside = (cand[..., 0] >= 0) & (cand[..., 0] < w) & (cand[..., 1] >= 0) & (cand[..., 1] < h)
        lin = np.where(inside, cand[..., 1] * w + cand[..., 0], 0)
        usable = inside & ok[lin]
        diff = _as_float(flat[lin], binary) - qf[s : s + rows, None, :]
        d2 = np.where(usable, np.einsum("nkd,nkd->nk", diff, diff), np.inf)
        best = np.argmin(d2, axis=1)
        bd = d2[np.arange(best.size), best]
        found = np.isfinite(bd)
        chosen = cand[np.arange(best.size), best].astype(np.float32)
        points[s : s + rows] = np.where(found[:, None], chosen, np.nan)
        dist[s : s + rows] = np.where(found, bd if binary else np.sqrt(bd), np.inf)
    return points, dist


def _pixel_of(index: np.ndarray, w: int) -> np.ndarray:
    pts = np.stack([index % w, index // w], axis=1).astype(np.float32)
    return np.where((index >= 0)[:, None], pts, np.nan)


def _errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    e = np.linalg.norm(np.asarray(pred, np.float64) - gt, axis=1)
    return np.where(np.isfinite(e), e, np.inf)


# ------------------------------------------------------------------------------- dense matching


def dense_matching(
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
      method: a method (see the module docstring).
      records: held-out records.
      radius: local search radius in pixels.
      thresholds: PCK thresholds in pixels.
      max_queries: at most this many ground-truth points per record (a fixed random subset
        from ``np.random.default_rng([seed, record index])``, the same for every method).
      seed: seed of that subset.
      max_elements: memory bound per distance chunk.

    Returns:
      ``{'thresholds', 'global_pck', 'local_pck'}`` (lists, percent) and ``n`` (points used).
    """
    _check_records(records)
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


# ----------------------------------------------------------------------------- keypoint matching


def detect_keypoints(image: np.ndarray, *, max_keypoints: int = 500, min_distance: float = 3.0) -> np.ndarray:
    """Shi-Tomasi corners (``cv2.goodFeaturesToTrack``, quality 0.01), ``(K, 2)`` float32 (x, y).

    The same keypoints are given to every method, so the comparison is of descriptors only.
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
      d1: ``(K1, D)``; d2: ``(K2, D)`` descriptors (packed uint8 when ``binary``).

    Returns:
      ``(M, 2)`` int64.
    """
    if d1.shape[0] == 0 or d2.shape[0] == 0:
        return np.zeros((0, 2), np.int64)
    fwd, _ = nearest_neighbours(d1, d2, binary=binary)
    bwd, _ = nearest_neighbours(d2, d1, binary=binary)
    i = np.arange(d1.shape[0])
    keep = bwd[fwd] == i
    return np.stack([i[keep], fwd[keep]], axis=1)


def fit_homography(record: PairRecord, *, tolerance: float = 0.05) -> np.ndarray:
    """The exact homography behind a record's correspondences (least squares on all of them).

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
    p = np.concatenate([m[:, :2], np.ones((m.shape[0], 1))], axis=1) @ h.T
    residual = np.linalg.norm(p[:, :2] / p[:, 2:] - m[:, 2:], axis=1).max()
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

    Returns:
      ``{'mma_thresholds', 'mma', 'homography_thresholds', 'homography_accuracy',
      'mean_matches', 'corner_errors'}`` (percentages; ``mma`` per D2-Net, a pair without
      matches scoring 0; a failed estimate has corner error inf).
    """
    _check_records(records)
    if keypoints is not None and len(keypoints) != len(records):
        raise ValueError(f"{len(records)} records but {len(keypoints)} keypoint pairs")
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
            proj = np.concatenate([p1, np.ones((p1.shape[0], 1))], axis=1) @ h_gt.T
            errors.append(np.linalg.norm(proj[:, :2] / proj[:, 2:] - p2, axis=1))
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
