"""Sparse matching: keypoints, descriptors at keypoints, and nearest-neighbour matchers.

What a user replacing ORB or SIFT in a feature-based pipeline needs (paper section 5.4: SAND
descriptors sampled at ORB keypoints, no patch aggregation):

* keypoints from OpenCV's detectors, ORB's oriented FAST (:func:`detect_orb`, the paper's) and
  Shi-Tomasi corners (:func:`detect_gftt`), returned as ``cv2.KeyPoint`` lists, strongest first,
  optionally spread over a grid (:func:`bucket`);
* descriptors at keypoints (:func:`describe`): ``(N, 2)`` points or ``cv2.KeyPoint`` lists,
  bilinear samples of a dense ``(H, W, D)`` map (:func:`sand_jax.sample`);
* matchers with the semantics of ``kornia.feature`` (0.9): :func:`match_nn`, :func:`match_mnn`,
  :func:`match_snn`, :func:`match_smnn`, each ``(desc1 (N1, D), desc2 (N2, D), ...) ->
  (distances (M, 1), indices (M, 2))``.

Matcher conventions (kornia's, restated):

* ``indices`` rows are ``(index in desc1, index in desc2)``, int32 here; ``distances`` is the
  L2 distance for ``nn``/``mnn``, the ratio nearest / second-nearest for ``snn``, and the larger
  of the two directions' ratios for ``smnn``. Ratio tests keep ``ratio <= th``.
* Ties for the nearest neighbour go to the lower index. The second-nearest distance counts
  multiplicity: two equally near candidates give the ratio 1.
* Rows come in increasing ``desc1`` index, except :func:`match_mnn` with ``N1 > N2``, whose rows
  come in increasing ``desc2`` index (as kornia's).
* The ratio tests need a second candidate: with fewer than two rows in ``desc2`` (both sets for
  ``smnn``), nothing matches.

Additions for sparse pipelines (keyword-only, off by default):

* ``binary=True``: packed-bit descriptors (uint8, e.g. ORB's 32 bytes) compared by Hamming
  distance, which is then what ``distances`` and the ratios are made of (the squared L2 distance
  of the unpacked 0/1 bits, so one code path serves both and Hamming ties are exact);
* ``window``: a search region on the displacement of each candidate, ``points2[j] -
  points1[i]`` inside ``[dx_lo, dx_hi] x [dy_lo, dy_hi]`` (an epipolar band for a rectified
  stereo pair, a box around the previous position for tracking). Candidates outside the window
  do not exist for that row: a row without candidates never matches, one with a single candidate
  fails the ratio tests, and "mutual" is judged among the allowed pairs.

Non-finite descriptors: a row of ``desc1`` or ``desc2`` holding a NaN or inf is treated as a
masked row (it does not exist): it never matches, and every other row matches exactly as if it
were absent. (Unmasked, one NaN row would make every distance comparison NaN and every row
fail.) A NaN keypoint position under a ``window`` is never inside it.

Memory: the distances are computed ``chunk_rows`` rows of ``desc1`` at a time (by default as
many as keep a chunk under ``max_elements`` floats, 4 M), with the column-wise nearest and
second-nearest carried through a ``lax.scan``, so 20k x 20k descriptors never form the full
400 M-entry matrix. :func:`match_masked` is the jittable core (static shapes: every row of
``desc1`` with a validity flag); the four ``match_*`` functions run it and drop the invalid rows
on the host, because their output length depends on the data.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax._api import sample
from sand_jax.evaluation.baselines import to_gray_uint8  # OpenCV-side helpers live with the baselines

__all__ = [
    "DEFAULT_MAX_ELEMENTS",
    "MAX_DETECT",
    "Window",
    "bucket",
    "describe",
    "detect_gftt",
    "detect_orb",
    "keypoint_array",
    "match_masked",
    "match_mnn",
    "match_nn",
    "match_smnn",
    "match_snn",
]

DEFAULT_MAX_ELEMENTS = 1 << 22  # floats per distance chunk (16 MiB in float32)
# The detectors' bound on max_keypoints: OpenCV's ORB sizes its buffers by it (10**9 is a
# std::bad_alloc), and no image has more corners worth keeping than pixels of a 1-Mpx frame.
MAX_DETECT = 1_000_000

Mode = Literal["nn", "mnn", "snn", "smnn"]
ArrayLike = jax.Array | np.ndarray
_MODES = ("nn", "mnn", "snn", "smnn")


class _WindowFields(NamedTuple):
    dx_lo: float
    dx_hi: float
    dy_lo: float
    dy_hi: float


class Window(_WindowFields):
    """Allowed displacements ``points2[j] - points1[i]``: ``dx_lo <= dx <= dx_hi`` and
    ``dy_lo <= dy <= dy_hi``, in pixels (inclusive; ``-inf``/``inf`` leave a side open).

    For a rectified stereo pair (left = 1, right = 2), disparities ``d = x1 - x2`` in
    ``[d_min, d_max]`` within ``b`` rows are ``Window(-d_max, -d_min, -b, b)``.

    Raises:
      ValueError: a bound that is NaN or not a number, or ``lo > hi`` (an empty window, which
        would silently match nothing), naming the bound. Traced bounds (under ``jax.jit``) are
        not checked.
    """

    __slots__ = ()

    def __new__(cls, dx_lo: float, dx_hi: float, dy_lo: float, dy_hi: float) -> Window:
        _check_window((dx_lo, dx_hi, dy_lo, dy_hi))
        return super().__new__(cls, dx_lo, dx_hi, dy_lo, dy_hi)


def _check_window(bounds) -> None:
    """The checks of :class:`Window` on concrete ``(dx_lo, dx_hi, dy_lo, dy_hi)``."""
    if len(bounds) != 4:
        raise ValueError(f"window must be (dx_lo, dx_hi, dy_lo, dy_hi), got {len(bounds)} values")
    if any(isinstance(v, jax.core.Tracer) for v in bounds):
        return
    values = []
    for name, v in zip(_WindowFields._fields, bounds):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"window: {name} must be a number, got {v!r}") from None
        if np.isnan(f):
            raise ValueError(f"window: {name} must be a number or +-inf, got nan")
        values.append(f)
    for axis in (0, 2):
        if values[axis] > values[axis + 1]:
            lo, hi = _WindowFields._fields[axis], _WindowFields._fields[axis + 1]
            raise ValueError(f"window: {lo} {values[axis]:g} > {hi} {values[axis + 1]:g}, an empty window")


# ------------------------------------------------------------------------------ keypoints


def keypoint_array(keypoints: Sequence[cv2.KeyPoint] | np.ndarray) -> np.ndarray:
    """``cv2.KeyPoint`` list or ``(N, 2)`` array -> float32 ``(N, 2)`` points ``(x, y)``."""
    if isinstance(keypoints, np.ndarray) or (
        hasattr(keypoints, "shape") and not isinstance(keypoints, (list, tuple))
    ):
        points = np.asarray(keypoints, np.float32)
        if points.ndim != 2 or points.shape[1] != 2:
            raise ValueError(f"keypoints: points must be (N, 2) (x, y), got shape {points.shape}")
        return points
    keypoints = list(keypoints)
    if not all(isinstance(k, cv2.KeyPoint) for k in keypoints):
        raise ValueError("keypoints: expected an (N, 2) array or a list of cv2.KeyPoint")
    if not keypoints:
        return np.zeros((0, 2), np.float32)
    return np.asarray(cv2.KeyPoint_convert(keypoints), np.float32).reshape(-1, 2)


def describe(dense: jax.Array | np.ndarray, keypoints: Sequence[cv2.KeyPoint] | np.ndarray) -> jax.Array:
    """Descriptors at keypoints: bilinear samples of a dense map, no aggregation over a patch.

    Args:
      dense: ``(H, W, D)`` dense descriptors (e.g. :func:`sand_jax.features`).
      keypoints: ``(N, 2)`` points ``(x, y)`` (pixel centres at integers) or ``N``
        ``cv2.KeyPoint`` (their ``pt``, which follows the same convention).

    Returns:
      ``(N, D)`` in ``dense``'s dtype; points outside the map take the border's value.
    """
    dense = jnp.asarray(dense)
    if dense.ndim != 3:
        raise ValueError(f"describe: dense must be (H, W, D), got shape {dense.shape}")
    points = keypoint_array(keypoints)
    return sample(dense, jnp.asarray(points))


def _gray(image: np.ndarray) -> np.ndarray:
    return to_gray_uint8(np.asarray(image))


def detect_orb(
    image: np.ndarray,
    *,
    max_keypoints: int = 2000,
    scale_factor: float = 1.2,
    n_levels: int = 8,
    fast_threshold: int = 20,
    edge_threshold: int = 19,
) -> list[cv2.KeyPoint]:
    """ORB's keypoints: oriented FAST on a scale pyramid, ranked by Harris score
    (``cv2.ORB.detect``), the detector of the paper's SLAM experiment.

    Args:
      image: ``(H, W)``, ``(H, W, 1|3)``, uint8 or float in [0, 1].
      max_keypoints: ORB's ``nfeatures``, 1 .. :data:`MAX_DETECT`.
      scale_factor, n_levels, fast_threshold, edge_threshold: ORB's parameters
        (``edge_threshold``: no keypoint closer than this to the border).

    Returns:
      ``cv2.KeyPoint`` list, strongest first; ``pt`` in full-resolution pixels.
    """
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or not (
        1 <= max_keypoints <= MAX_DETECT
    ):
        raise ValueError(f"detect_orb: max_keypoints must be an integer 1..{MAX_DETECT}, got {max_keypoints!r}")
    orb = cv2.ORB_create(
        nfeatures=int(max_keypoints), scaleFactor=float(scale_factor), nlevels=int(n_levels),
        edgeThreshold=int(edge_threshold), fastThreshold=int(fast_threshold),
        patchSize=31,
    )
    keypoints = orb.detect(_gray(image), None)
    return sorted(keypoints, key=lambda k: -k.response)


def detect_gftt(
    image: np.ndarray,
    *,
    max_keypoints: int = 2000,
    quality: float = 0.01,
    min_distance: float = 7.0,
    block_size: int = 3,
    harris: bool = False,
) -> list[cv2.KeyPoint]:
    """Shi-Tomasi (or Harris) corners, ``cv2.GFTTDetector``.

    Args:
      image: ``(H, W)``, ``(H, W, 1|3)``, uint8 or float in [0, 1].
      max_keypoints: at most this many corners, 1 .. :data:`MAX_DETECT`.
      quality: minimum corner quality relative to the best.
      min_distance: minimum distance between corners, pixels.
      block_size: window of the structure tensor.
      harris: the Harris response instead of the minimum eigenvalue.

    Returns:
      ``cv2.KeyPoint`` list, strongest first.
    """
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or not (
        1 <= max_keypoints <= MAX_DETECT
    ):
        raise ValueError(f"detect_gftt: max_keypoints must be an integer 1..{MAX_DETECT}, got {max_keypoints!r}")
    gftt = cv2.GFTTDetector_create(
        maxCorners=int(max_keypoints), qualityLevel=float(quality), minDistance=float(min_distance),
        blockSize=int(block_size), useHarrisDetector=bool(harris),
    )
    keypoints = gftt.detect(_gray(image), None)
    return sorted(keypoints, key=lambda k: -k.response)


def bucket(
    keypoints: Sequence[cv2.KeyPoint], image_hw: tuple[int, int], *, grid: tuple[int, int], per_cell: int
) -> list[cv2.KeyPoint]:
    """The ``per_cell`` strongest keypoints of each cell of a ``grid = (rows, cols)`` over the
    image, so that a textured corner cannot take every keypoint (pose estimates need spread).

    Returns the kept keypoints, strongest first (ties in input order).
    """
    rows, cols = int(grid[0]), int(grid[1])
    if rows < 1 or cols < 1 or per_cell < 1:
        raise ValueError(f"bucket: grid and per_cell must be >= 1, got {grid} and {per_cell}")
    h, w = int(image_hw[0]), int(image_hw[1])
    order = sorted(range(len(keypoints)), key=lambda i: -keypoints[i].response)
    counts: dict[tuple[int, int], int] = {}
    kept = []
    for i in order:
        x, y = keypoints[i].pt
        cell = (min(max(int(y * rows / h), 0), rows - 1), min(max(int(x * cols / w), 0), cols - 1))
        if counts.get(cell, 0) < per_cell:
            counts[cell] = counts.get(cell, 0) + 1
            kept.append(keypoints[i])
    return kept


# ------------------------------------------------------------------------------- matchers


class _Neighbours(NamedTuple):
    index12: jax.Array  # (N1,) nearest row of desc2 per row of desc1
    first12: jax.Array  # (N1,) its squared distance (inf: no candidate)
    second12: jax.Array  # (N1,) second-smallest squared distance (with multiplicity)
    index21: jax.Array  # (N2,)
    first21: jax.Array
    second21: jax.Array


def _as_float(desc: jax.Array, binary: bool) -> jax.Array:
    if binary:
        # 0/1 floats: their squared Euclidean distance is the Hamming distance, exact in float32.
        return jnp.unpackbits(desc, axis=-1).astype(jnp.float32)
    return desc.astype(jnp.float32)


def _two_nearest(
    desc1: jax.Array,
    desc2: jax.Array,
    valid1: jax.Array,
    valid2: jax.Array,
    points1: jax.Array | None,
    points2: jax.Array | None,
    window: jax.Array | None,
    *,
    binary: bool,
    chunk_rows: int,
) -> _Neighbours:
    """Nearest and second-nearest in both directions, ``chunk_rows`` rows of desc1 at a time."""
    f1 = _as_float(desc1, binary)
    f2 = _as_float(desc2, binary)
    n1, n2 = f1.shape[0], f2.shape[0]
    n_chunks = -(-n1 // chunk_rows)
    pad = n_chunks * chunk_rows - n1
    f1p = jnp.pad(f1, ((0, pad), (0, 0)))
    valid1 = jnp.pad(valid1, (0, pad))
    norms2 = jnp.sum(f2 * f2, axis=1)
    p1p = jnp.pad(points1, ((0, pad), (0, 0))) if points1 is not None else jnp.zeros((n1 + pad, 2))
    cols = jnp.arange(n2, dtype=jnp.int32)
    rows_idx = jnp.arange(chunk_rows, dtype=jnp.int32)
    inf = jnp.float32(jnp.inf)

    def body(carry, xs):
        best, second, index = carry
        rows, ok, p, start = xs
        d = (
            jnp.sum(rows * rows, axis=1)[:, None] + norms2[None, :]
            - 2.0 * jnp.dot(rows, f2.T, precision=jax.lax.Precision.HIGHEST)
        )
        d = jnp.maximum(d, 0.0)  # the expansion can dip below zero for near-equal vectors
        allowed = ok[:, None] & valid2[None, :]
        if window is not None:
            delta = points2[None, :, :] - p[:, None, :]
            allowed = allowed & (
                (delta[..., 0] >= window[0]) & (delta[..., 0] <= window[1])
                & (delta[..., 1] >= window[2]) & (delta[..., 1] <= window[3])
            )
        d = jnp.where(allowed, d, inf)
        # Rows: argmin takes the first of tied minima; masking only that column keeps a tied
        # twin as the second, so equal neighbours give the ratio 1 (topk's multiplicity).
        # (min, then the first index attaining it: two plain reductions, which XLA:CPU
        # vectorises, where argmin's variadic reduction is several times slower.)
        first = jnp.min(d, axis=1)
        j = jnp.min(jnp.where(d == first[:, None], cols[None, :], n2), axis=1)
        j = jnp.where(j == n2, 0, j)
        sec = jnp.min(jnp.where(cols[None, :] == j[:, None], inf, d), axis=1)
        # Columns: this chunk's two smallest, merged with those of the earlier (lower) rows.
        kb = jnp.min(d, axis=0)
        i = jnp.min(jnp.where(d == kb[None, :], rows_idx[:, None], chunk_rows), axis=0)
        i = jnp.where(i == chunk_rows, 0, i)
        ks = jnp.min(jnp.where(rows_idx[:, None] == i[None, :], inf, d), axis=0)
        better = kb < best  # strict: a tie keeps the earlier, lower row
        new_index = jnp.where(better, start + i, index)
        new_second = jnp.minimum(jnp.maximum(best, kb), jnp.minimum(second, ks))
        return (jnp.minimum(best, kb), new_second, new_index), (j, first, sec)

    init = (jnp.full((n2,), inf), jnp.full((n2,), inf), jnp.zeros((n2,), jnp.int32))
    xs = (
        f1p.reshape(n_chunks, chunk_rows, -1),
        valid1.reshape(n_chunks, chunk_rows),
        p1p.reshape(n_chunks, chunk_rows, 2).astype(jnp.float32),
        (jnp.arange(n_chunks) * chunk_rows).astype(jnp.int32),
    )
    (b21, s21, i21), (j12, f12, s12) = jax.lax.scan(body, init, xs)
    return _Neighbours(
        j12.reshape(-1)[:n1].astype(jnp.int32), f12.reshape(-1)[:n1], s12.reshape(-1)[:n1],
        i21, b21, s21,
    )


def _ratio(first: jax.Array, second: jax.Array, binary: bool) -> jax.Array:
    if not binary:
        first, second = jnp.sqrt(first), jnp.sqrt(second)
    return first / second  # 0 / 0 (two identical candidates at distance 0) is NaN: rejected


class _Candidates(NamedTuple):
    index: jax.Array  # (N1,) nearest row of desc2
    distance: jax.Array  # (N1,) its distance (Hamming bits when binary)
    found: jax.Array  # (N1,) a candidate exists
    mutual: jax.Array  # (N1,) desc1's row is also the nearest of that desc2 row
    ratio12: jax.Array  # (N1,) nearest / second-nearest, inf without a second candidate
    ratio21: jax.Array  # (N1,) the same for the desc2 row, back to desc1


@functools.partial(jax.jit, static_argnames=("binary", "chunk_rows"))
def _candidates(desc1, desc2, valid1, valid2, points1, points2, window, *, binary, chunk_rows):
    # One compiled function serves every mode: the modes differ only in cheap selections.
    nb = _two_nearest(
        desc1, desc2, valid1, valid2, points1, points2, window, binary=binary, chunk_rows=chunk_rows
    )
    n1 = desc1.shape[0]
    j = nb.index12
    # The matched pair's distance computed directly: the expansion loses precision near zero.
    diff = _as_float(desc1, binary) - _as_float(desc2, binary)[j]
    sq = jnp.sum(diff * diff, axis=1)
    inf = jnp.float32(jnp.inf)
    # Without a second candidate the ratio is undefined: inf fails every threshold.
    ratio12 = jnp.where(jnp.isfinite(nb.second12), _ratio(nb.first12, nb.second12, binary), inf)
    ratio21 = jnp.where(jnp.isfinite(nb.second21), _ratio(nb.first21, nb.second21, binary), inf)[j]
    return _Candidates(
        j, sq if binary else jnp.sqrt(sq), jnp.isfinite(nb.first12),
        nb.index21[j] == jnp.arange(n1, dtype=jnp.int32), ratio12, ratio21,
    )


def _select(c: _Candidates, mode: str, th) -> tuple[jax.Array, jax.Array]:
    """``(score, valid)`` of each row under ``mode`` (kornia's rules; NaN ratios fail)."""
    if mode == "nn":
        return c.distance, c.found
    if mode == "mnn":
        return c.distance, c.found & c.mutual
    if mode == "snn":
        return c.ratio12, c.found & (c.ratio12 <= th)
    return (jnp.maximum(c.ratio12, c.ratio21),
            c.found & c.mutual & (c.ratio12 <= th) & (c.ratio21 <= th))


def _check_descriptors(name: str, desc1, desc2, binary: bool) -> tuple[jax.Array, jax.Array]:
    desc1, desc2 = jnp.asarray(desc1), jnp.asarray(desc2)
    if desc1.ndim != 2 or desc2.ndim != 2 or desc1.shape[1] != desc2.shape[1]:
        raise ValueError(
            f"{name}: desc1 (N1, D) and desc2 (N2, D) must share D, got {desc1.shape} and {desc2.shape}"
        )
    if binary and (desc1.dtype != jnp.uint8 or desc2.dtype != jnp.uint8):
        raise ValueError(f"{name}: binary descriptors must be packed uint8, got {desc1.dtype} and {desc2.dtype}")
    return desc1, desc2


def match_masked(
    desc1: jax.Array | np.ndarray,
    desc2: jax.Array | np.ndarray,
    *,
    mode: Mode = "nn",
    th: float = 0.8,
    binary: bool = False,
    mask1: jax.Array | np.ndarray | None = None,
    mask2: jax.Array | np.ndarray | None = None,
    points1: jax.Array | np.ndarray | None = None,
    points2: jax.Array | np.ndarray | None = None,
    window: Window | None = None,
    chunk_rows: int | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Every row of ``desc1`` with its candidate match and whether ``mode`` keeps it (static
    shapes: jittable, vmappable; see the module docstring for the conventions).

    Args:
      desc1: ``(N1, D)`` descriptors (packed uint8 when ``binary``).
      desc2: ``(N2, D)``.
      mode: ``'nn'``, ``'mnn'``, ``'snn'`` or ``'smnn'`` (kornia's ``match_<mode>``).
      th: ratio threshold of ``snn``/``smnn`` (kept when ``ratio <= th``).
      binary: Hamming distance on packed bits.
      mask1, mask2: optional ``(N1,)``, ``(N2,)`` bool: rows that are False do not exist
        (padding; kornia's ``match_smnn_batched`` masks). Rows with a NaN or inf value are
        masked the same way: they never match, and the other rows match as without them.
      points1, points2: ``(N1, 2)``, ``(N2, 2)`` keypoint positions, needed with ``window``.
      window: allowed displacements ``points2[j] - points1[i]`` (:class:`Window`).
      chunk_rows: rows of desc1 per distance chunk; default ``max_elements // N2``.
      max_elements: floats per chunk when ``chunk_rows`` is None.

    Returns:
      ``(scores (N1, 1) float32, indices (N1, 2) int32, valid (N1,) bool)``: the distance (or
      ratio) and ``(i, j)`` of each row's nearest neighbour, and whether the pair is a match.
    """
    desc1, desc2 = _check_descriptors("match_masked", desc1, desc2, binary)
    if mode not in _MODES:
        raise ValueError(f"match_masked: mode must be one of {_MODES}, got {mode!r}")
    n1, n2 = desc1.shape[0], desc2.shape[0]
    if window is not None:
        if points1 is None or points2 is None:
            raise ValueError("match_masked: a window needs points1 and points2")
        points1, points2 = jnp.asarray(points1, jnp.float32), jnp.asarray(points2, jnp.float32)
        if points1.shape != (n1, 2) or points2.shape != (n2, 2):
            raise ValueError(
                f"match_masked: points1 must be ({n1}, 2) and points2 ({n2}, 2), got "
                f"{points1.shape} and {points2.shape}"
            )
        try:
            _check_window(tuple(window))
        except ValueError as e:
            raise ValueError(f"match_masked: {e}") from None
        window = jnp.asarray(tuple(window), jnp.float32)
    else:
        points1 = points2 = None
    # NumPy for the all-valid masks: an eager jnp.ones compiles one program per row count.
    valid1 = np.ones((n1,), bool) if mask1 is None else jnp.asarray(mask1, bool)
    valid2 = np.ones((n2,), bool) if mask2 is None else jnp.asarray(mask2, bool)
    if valid1.shape != (n1,) or valid2.shape != (n2,):
        raise ValueError(
            f"match_masked: mask1 must be ({n1},) and mask2 ({n2},), got {valid1.shape} and {valid2.shape}"
        )
    if not np.isfinite(th):
        raise ValueError(f"match_masked: th must be finite, got {th}")
    if n1 == 0 or n2 == 0:
        return jnp.zeros((n1, 1), jnp.float32), jnp.zeros((n1, 2), jnp.int32), jnp.zeros((n1,), bool)
    # Sizes are padded up to a few buckets per octave (masked rows), so that keypoint sets whose
    # counts change every frame share a handful of compiled matchers. The padding happens
    # before the compiled call (on the host for concrete arrays): the program sees only the
    # bucket sizes, never N1 or N2.
    m1, m2 = _bucket(n1), _bucket(n2)
    if chunk_rows is None:
        chunk_rows = max(1, min(m1, int(max_elements) // m2))
    elif chunk_rows < 1:
        raise ValueError(f"match_masked: chunk_rows must be >= 1, got {chunk_rows}")
    padded = [_pad_rows(a, m) for a, m in ((desc1, m1), (desc2, m2), (valid1, m1), (valid2, m2))]
    if points1 is not None:
        points1, points2 = _pad_rows(points1, m1), _pad_rows(points2, m2)
    scores, indices, valid = _match_all(
        *padded, points1, points2, window, jnp.float32(th), binary=bool(binary), chunk_rows=int(chunk_rows),
    )
    k = _MODES.index(mode)
    return scores[k, :n1], indices[:n1], valid[k, :n1]


@functools.partial(jax.jit, static_argnames=("binary", "chunk_rows"))
def _match_all(desc1, desc2, valid1, valid2, points1, points2, window, th, *, binary, chunk_rows):
    """Finds the candidates of bucket-padded rows and scores every mode in one compiled call
    (so that the host does no per-op dispatch): ``scores (4, M1, 1)``, ``indices (M1, 2)``,
    ``valid (4, M1)`` in the order of ``_MODES``."""
    n1 = desc1.shape[0]
    if not binary:  # a non-finite row never matches; zeroed, it cannot turn others' distances NaN
        desc1, valid1 = _mask_non_finite(desc1, valid1)
        desc2, valid2 = _mask_non_finite(desc2, valid2)
    c = _candidates(
        desc1, desc2, valid1, valid2, points1, points2, window, binary=binary, chunk_rows=chunk_rows
    )
    selected = [_select(c, mode, th) for mode in _MODES]
    scores = jnp.stack([s[:n1, None].astype(jnp.float32) for s, _ in selected])
    valid = jnp.stack([v[:n1] for _, v in selected])
    indices = jnp.stack([jnp.arange(n1, dtype=jnp.int32), c.index[:n1]], axis=1)
    return scores, indices, valid


def _mask_non_finite(desc: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    finite = jnp.all(jnp.isfinite(desc), axis=1)
    return jnp.where(finite[:, None], desc, jnp.zeros((), desc.dtype)), valid & finite


def _bucket(n: int) -> int:
    """``n`` rounded up to a multiple of a quarter of its octave (at most 25 % padding), >= 16."""
    if n <= 16:
        return 16
    step = 1 << max(int(n - 1).bit_length() - 3, 0)
    return -(-n // step) * step


def _pad_rows(x: jax.Array | np.ndarray, n: int) -> jax.Array | np.ndarray:
    """``x`` zero-padded to ``n`` rows: with NumPy for concrete arrays (an eager ``jnp.pad``
    would compile one small program per row count), traced under a caller's transformation."""
    pad = ((0, n - x.shape[0]),) + ((0, 0),) * (x.ndim - 1)
    if isinstance(x, jax.core.Tracer):
        return jnp.pad(x, pad)
    return np.pad(np.asarray(x), pad)


def _compact(scores, indices, valid, *, by_second: bool = False) -> tuple[np.ndarray, np.ndarray]:
    scores, indices, valid = np.asarray(scores), np.asarray(indices), np.asarray(valid)
    keep = np.flatnonzero(valid)
    if by_second:  # kornia's match_mnn with N1 > N2 lists the matches in desc2's order
        keep = keep[np.argsort(indices[keep, 1], kind="stable")]
    return scores[keep].reshape(-1, 1), indices[keep].reshape(-1, 2)


def _match(mode: Mode, desc1, desc2, th, binary, points1, points2, window, chunk_rows, max_elements):
    out = match_masked(
        desc1, desc2, mode=mode, th=th, binary=binary, points1=points1, points2=points2,
        window=window, chunk_rows=chunk_rows, max_elements=max_elements,
    )
    by_second = mode == "mnn" and np.shape(desc1)[0] > np.shape(desc2)[0]
    return _compact(*out, by_second=by_second)


def match_nn(
    desc1: ArrayLike, desc2: ArrayLike, *, binary: bool = False, points1: ArrayLike | None = None,
    points2: ArrayLike | None = None, window: Window | None = None,
    chunk_rows: int | None = None, max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour in ``desc2`` of every row of ``desc1`` (``kornia.feature.match_nn``).

    Args:
      desc1: ``(N1, D)``; desc2: ``(N2, D)`` (packed uint8 when ``binary``).
      binary, points1, points2, window, chunk_rows, max_elements: see :func:`match_masked`.

    Returns:
      ``(distances (M, 1) float32, indices (M, 2) int32)``; ``M = N1`` (rows with no candidate
      in their ``window`` are left out), ``(0, 1)`` and ``(0, 2)`` when either set is empty.
    """
    return _match("nn", desc1, desc2, 0.0, binary, points1, points2, window, chunk_rows, max_elements)


def match_mnn(
    desc1: ArrayLike, desc2: ArrayLike, *, binary: bool = False, points1: ArrayLike | None = None,
    points2: ArrayLike | None = None, window: Window | None = None,
    chunk_rows: int | None = None, max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours (``kornia.feature.match_mnn``).

    Args: as :func:`match_nn`.

    Returns:
      ``(distances (M, 1), indices (M, 2))``, ``M <= min(N1, N2)``; in desc1's order, or in
      desc2's when ``N1 > N2``.
    """
    return _match("mnn", desc1, desc2, 0.0, binary, points1, points2, window, chunk_rows, max_elements)


def match_snn(
    desc1: ArrayLike, desc2: ArrayLike, th: float = 0.8, *, binary: bool = False,
    points1: ArrayLike | None = None, points2: ArrayLike | None = None, window: Window | None = None,
    chunk_rows: int | None = None, max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours passing Lowe's ratio test, ``nearest / second <= th``
    (``kornia.feature.match_snn``).

    Returns:
      ``(ratios (M, 1), indices (M, 2))``, ``M <= N1``, in desc1's order.
    """
    return _match("snn", desc1, desc2, th, binary, points1, points2, window, chunk_rows, max_elements)


def match_smnn(
    desc1: ArrayLike, desc2: ArrayLike, th: float = 0.95, *, binary: bool = False,
    points1: ArrayLike | None = None, points2: ArrayLike | None = None, window: Window | None = None,
    chunk_rows: int | None = None, max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours passing the ratio test in both directions
    (``kornia.feature.match_smnn``).

    Returns:
      ``(ratios (M, 1), indices (M, 2))``: the larger of the two ratios; in desc1's order.
    """
    return _match("smnn", desc1, desc2, th, binary, points1, points2, window, chunk_rows, max_elements)
