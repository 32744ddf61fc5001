"""Exact nearest-neighbour search over descriptors, in bounded memory.

Dense matching compares every query with every pixel of the other image (a 500 x 741 image has
370k candidates), so the search is chunked: at most about ``max_elements`` floats (distances, or
candidates converted to floats) are held at once, and no all-pairs matrix is ever built.

Binary descriptors (packed uint8 bits, e.g. ORB) are unpacked to 0/1 floats chunk by chunk: their
squared Euclidean distance is then the Hamming distance, so one code path serves both kinds.

:func:`nearest_neighbours` searches a whole candidate set (global matching);
:func:`nearest_in_window` searches the pixels of a dense map within a radius of a centre per query
(local matching, the analogue of the local negatives of table 1 of Spencer et al., CVPR 2019).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DEFAULT_MAX_ELEMENTS", "nearest_in_window", "nearest_neighbours"]

DEFAULT_MAX_ELEMENTS = 1 << 24  # 16 M floats (64 MiB) per distance chunk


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
      candidate_valid: optional ``(M,)`` bool; invalid candidates are never chosen, and
        neither is a candidate with a NaN or inf value.
      max_elements: at most about this many floats (distances, or converted candidates) are
        held at once.

    Returns:
      ``(index (N,) int64, distance (N,) float64)``: Euclidean distance, or Hamming bits when
      ``binary``; index -1 and distance inf when no candidate is valid or the query holds a
      NaN or inf. Ties go to the lowest index; non-finite rows never change the others'
      results.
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
    # Non-finite rows are masked and zeroed: one NaN in a product would poison a whole chunk.
    qf = _as_float(q, binary)
    q_ok = np.all(np.isfinite(qf), axis=1)
    qf = np.where(q_ok[:, None], qf, np.float32(0))
    dim = qf.shape[1]
    # Candidates in blocks (converted to floats block by block: packed bits expand 32x), queries
    # in blocks, so that no more than about max_elements floats are held for either.
    cols = max(1, min(m, int(max_elements) // dim))
    rows = max(1, int(max_elements) // cols)
    best = np.full(q.shape[0], np.inf, np.float32)
    for c0 in range(0, m, cols):
        cf = _as_float(c[c0 : c0 + cols], binary)
        finite = np.all(np.isfinite(cf), axis=1)
        cf = np.where(finite[:, None], cf, np.float32(0))
        usable = ok[c0 : c0 + cols] & finite
        cn = np.where(usable, np.einsum("md,md->m", cf, cf), np.inf).astype(np.float32)
        for s in range(0, q.shape[0], rows):
            # ||q - c||^2 - ||q||^2: the query's own norm does not change its argmin.
            d2 = cn[None, :] - 2.0 * (qf[s : s + rows] @ cf.T)
            j = np.argmin(d2, axis=1)
            v = d2[np.arange(j.size), j]
            better = v < best[s : s + rows]  # strict: ties keep the lower index
            best[s : s + rows] = np.where(better, v, best[s : s + rows])
            index[s : s + rows] = np.where(better, c0 + j, index[s : s + rows])
    index[~q_ok] = -1
    found = index >= 0
    # The winners' distances, computed directly (the expansion loses precision near zero).
    exact = np.full(q.shape[0], np.inf)
    exact[found] = np.sum((qf[found] - _as_float(c[index[found]], binary)) ** 2, axis=1, dtype=np.float64)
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
    ok = np.ones((h, w), bool) if dense_valid is None else np.asarray(dense_valid, bool)
    if ok.size != h * w:
        raise ValueError(f"nearest_in_window: dense_valid must be ({h}, {w}), got {ok.shape}")
    ok = ok.reshape(-1)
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
