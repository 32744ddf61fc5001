"""Match two images: keypoints, SAND descriptors there, a matcher and a robust model
(``python -m sand_jax match``).

:func:`match_pair` runs the whole pipeline on two images and returns a :class:`PairMatches`:

1. the dense map of each image (:func:`dense_maps`: :func:`sand_jax.features`, at
   ``resolution`` F of the image's size when F < 1, tile by tile with ``tile``), normalised
   per channel group as the model's own evaluation does when it trained with ``l2_normalize``;
2. keypoints (:func:`detect`): SAND's own (:func:`sand_jax.keypoints.detect_sand` on the map),
   SIFT's locations (``cv2.SIFT``, each location once:
   :func:`sand_jax.evaluation.keypoint_matching.detect_keypoints`), ORB's (:func:`sand_jax.matching.detect_orb`), Shi-Tomasi corners
   (:func:`sand_jax.matching.detect_gftt`) or every ``stride``-th pixel (``dense``), at most
   ``keypoints`` per image, always in full-resolution pixels;
3. SAND descriptors at the keypoints (bilinear samples of the map, :func:`sand_jax.sample` as in
   :func:`sand_jax.matching.describe`, the points scaled into it when F < 1), and, for ``compare``, SIFT's and ORB's descriptors at the
   same keypoints (:class:`sand_jax.evaluation.baselines.SIFT` / ``ORB``: upright, at a fixed
   size, computed by OpenCV at the rounded points);
4. a matcher of :mod:`sand_jax.matching` (``mnn``, ``snn``, ``smnn``; Hamming for ORB);
5. a robust model (:func:`fit_model`): ``cv2.findHomography`` or ``cv2.findFundamentalMat``
   with MAGSAC++ (``cv2.USAC_MAGSAC``) or RANSAC, ``threshold`` px, OpenCV's RNG seeded 0.

Coordinates are ``(x, y)``, pixel centres at integers, in the images as given. A map at
resolution F is computed on the image resized to ``round(F H) x round(F W)`` (``cv2.INTER_AREA``);
a point ``x`` maps to ``(x + 0.5) Wm / W - 0.5`` in it (pixel areas aligned, as ``cv2.resize``).

Errors (:class:`MatchError`, one line naming the problem, raised before anything is computed
where they can be known before): bad options, an image that cannot be read (named), images of
different channel counts (grey against colour; an alpha channel is dropped, as every reader of
the project does), maps too large for the memory available (:func:`check_memory`, estimated
before computing, with the ``tile`` or ``resolution`` that would fit), and fewer matches than
the model needs (after matching; fewer keypoints than that already before the network runs,
for the detectors that do not read the map).
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import matching
from sand_jax._api import sample
from sand_jax.atomic import write_bytes_atomic
from sand_jax.data import formats
from sand_jax.data.record import DataError
from sand_jax.describe import ImageError, read_checked_image
from sand_jax.evaluation import baselines
from sand_jax.evaluation.keypoint_matching import detect_keypoints
from sand_jax.keypoints import detect_sand
from sand_jax.nn.network import DEFAULT_PADDING
from sand_jax.tiling import MIN_TILE, check_tile, encoder_reach
from sand_jax.visualize import labelled, match_picture, mosaic

if TYPE_CHECKING:  # the type only: matching needs no Orbax until a MODEL string is loaded
    from sand_jax.models import Model

__all__ = [
    "COMPARE",
    "DETECTORS",
    "ESTIMATORS",
    "MATCHERS",
    "MIN_MATCHES",
    "MODELS",
    "MatchError",
    "MatchOptions",
    "Matches",
    "PairMatches",
    "available_memory",
    "check_memory",
    "check_output_dir",
    "dense_maps",
    "describe_at",
    "detect",
    "fit_model",
    "map_hw",
    "match_descriptors",
    "match_pair",
    "memory_estimate",
    "output_names",
    "read_pair",
    "to_map",
    "write_outputs",
]

DETECTORS = ("sand", "sift", "orb", "gftt", "dense")
MATCHERS = ("mnn", "snn", "smnn")
MODELS = ("homography", "fundamental", "none")
ESTIMATORS = ("magsac", "ransac")
COMPARE = ("sift", "orb")
# The fewest matches each model is estimated from (OpenCV's RANSAC refuses F from fewer than 8).
MIN_MATCHES = {"homography": 4, "fundamental": 8, "none": 0}
_ESTIMATOR_FLAGS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}
MIN_MAP_SIDE = 16  # px: a map smaller than this on a side has no keypoints worth the name
MAX_KEYPOINTS = matching.MAX_DETECT

# Memory of one untiled forward pass besides its output, per pixel of the zero-padded input:
# docs/export.md measures 1180 MiB above the baseline at 1000x1500 (1100 x 1600 padded), of
# which 183 MiB is the output map, i.e. about 594 B per padded pixel; rounded up.
NETWORK_BYTES_PER_PIXEL = 600
# Tiled (sand_jax.tiling): the stitched encoder maps, about 20 floats per padded pixel, plus
# one tile's activations with the encoder's reach on either side.
STITCHED_BYTES_PER_PIXEL = 80
MEMORY_HEADROOM = 0.8  # the share of the available memory a map may take


class MatchError(ValueError):
    """A problem with the inputs of :func:`match_pair` (one line naming it)."""


@dataclasses.dataclass(frozen=True)
class MatchOptions:
    """What :func:`match_pair` does (module docstring).

    Attributes:
      detector: one of :data:`DETECTORS`.
      keypoints: the budget per image, 1 .. :data:`MAX_KEYPOINTS` (not used by ``dense``).
      stride: ``dense``: every ``stride``-th pixel of each row and column, from the first.
      matcher: one of :data:`MATCHERS`.
      ratio: the ratio test's threshold of ``snn`` / ``smnn``, in (0, 1]; None: the library's
        default (0.8 for ``snn``, 0.95 for ``smnn``, kornia's).
      model: one of :data:`MODELS`.
      estimator: ``magsac`` (``cv2.USAC_MAGSAC``) or ``ransac`` (``cv2.RANSAC``).
      threshold: the robust model's inlier threshold, px (> 0).
      resolution: the dense map's scale F, in (0, 1] (1: the image's own size).
      tile: compute each map tile by tile (:func:`sand_jax.tiling.features_tiled`); None: at once.
      compare: further descriptors at the same keypoints, from :data:`COMPARE`.
      padding: the network's zero border, px.
    """

    detector: str = "sift"
    keypoints: int = 2000
    stride: int = 8
    matcher: str = "mnn"
    ratio: float | None = None
    model: str = "homography"
    estimator: str = "magsac"
    threshold: float = 3.0
    resolution: float = 1.0
    tile: tuple[int, int] | None = None
    compare: tuple[str, ...] = ()
    padding: int = DEFAULT_PADDING

    def check(self) -> None:
        """Raises :class:`MatchError` naming the first bad option (as its flag)."""
        for flag, value, choices in (("--detector", self.detector, DETECTORS), ("--matcher", self.matcher, MATCHERS),
                                     ("--model", self.model, MODELS), ("--estimator", self.estimator, ESTIMATORS)):
            if value not in choices:
                raise MatchError(f"{flag} must be one of {', '.join(choices)}; got {value!r}")
        for flag, value in (("--keypoints", self.keypoints), ("--stride", self.stride)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise MatchError(f"{flag} must be a positive integer, got {value!r}")
        if self.keypoints > MAX_KEYPOINTS:
            raise MatchError(f"--keypoints must be at most {MAX_KEYPOINTS}, got {self.keypoints}")
        if self.ratio is not None and not (math.isfinite(self.ratio) and 0 < self.ratio <= 1):
            raise MatchError(f"--ratio must be in (0, 1], got {self.ratio!r}")
        if self.ratio is not None and self.matcher == "mnn":
            raise MatchError("--ratio applies to --matcher snn or smnn, not mnn")
        if not (math.isfinite(self.threshold) and self.threshold > 0):
            raise MatchError(f"--threshold must be a positive number of pixels, got {self.threshold!r}")
        if not (math.isfinite(self.resolution) and 0 < self.resolution <= 1):
            raise MatchError(f"--resolution must be in (0, 1], got {self.resolution!r}")
        if self.tile is not None:
            try:
                check_tile(self.tile)
            except ValueError as e:
                raise MatchError(f"--{e}") from None
        bad = [c for c in self.compare if c not in COMPARE]
        if bad:
            raise MatchError(f"--compare takes {', '.join(COMPARE)}; got {', '.join(map(repr, bad))}")
        if len(set(self.compare)) != len(self.compare):
            raise MatchError(f"--compare names a descriptor twice: {','.join(self.compare)}")
        if self.padding < 0:
            raise MatchError(f"--padding must be >= 0, got {self.padding}")


@dataclasses.dataclass(frozen=True)
class Matches:
    """One descriptor's matches of a pair.

    Attributes:
      descriptor: its name (``SAND``, ``SIFT``, ``ORB``).
      points1, points2: ``(M, 2)`` float32 matched keypoints ``(x, y)`` in image 1 and 2.
      indices: ``(M, 2)`` int64 rows of the pair's keypoints (``PairMatches.keypoints1/2``).
      scores: ``(M,)`` float32, the matcher's: descriptor distance (``mnn``) or ratio
        (``snn``, ``smnn``); lower is better.
      inliers: ``(M,)`` bool, the robust model's inliers (all False with ``model`` none or
        when no model was found).
      model: ``homography``, ``fundamental`` or ``none``.
      matrix: ``(3, 3)`` float64, the model (``H`` maps image 1 to image 2; ``F`` with
        ``x2^T F x1 = 0``); all NaN when there is none.
      described: ``(2,)`` keypoints the descriptor could describe in each image (OpenCV's may
        drop some; SAND describes all).
      note: why no model was fitted (too few matches, the estimator found none), or ``''``.
    """

    descriptor: str
    points1: np.ndarray
    points2: np.ndarray
    indices: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray
    model: str
    matrix: np.ndarray
    described: tuple[int, int]
    note: str = ""

    @property
    def found(self) -> bool:
        """Whether a model was estimated."""
        return bool(np.all(np.isfinite(self.matrix)))

    def summary(self, keypoints: tuple[int, int], matcher: str) -> str:
        """One line: keypoints per image, matches, inliers, the model."""
        m = self.points1.shape[0]
        kp = f"{keypoints[0]} / {keypoints[1]} keypoints"
        if self.described != keypoints:
            kp += f" ({self.described[0]} / {self.described[1]} described)"
        line = f"{self.descriptor}: {kp}, {m} matches ({matcher})"
        if self.model == "none":
            return line + ", no model"
        if not self.found:
            return f"{line}, no {self.model}: {self.note}"
        n_in = int(self.inliers.sum())
        values = " ".join(f"{v:.4g}" for v in (self.matrix / _scale(self.matrix)).ravel())
        name = "H" if self.model == "homography" else "F"
        return f"{line}, {n_in} inliers ({100 * n_in / max(m, 1):.0f} %), {self.model} {name} = [{values}]"


def _scale(matrix: np.ndarray) -> float:
    """The entry a model is shown relative to: ``H[2, 2]`` (when not ~0), else the largest."""
    if abs(matrix[2, 2]) > 1e-12:
        return float(matrix[2, 2])
    return float(np.max(np.abs(matrix))) or 1.0


@dataclasses.dataclass(frozen=True)
class PairMatches:
    """What :func:`match_pair` found.

    Attributes:
      keypoints1, keypoints2: ``(N1, 2)``, ``(N2, 2)`` float32 keypoints ``(x, y)``.
      results: SAND's :class:`Matches` first, then one per ``compare`` descriptor.
      options: the options used.
      map_hw: the dense maps' ``(H, W)`` (the images' at resolution 1).
      seconds: wall time per stage (``features``, ``detect``, ``describe``, ``match``, ``model``).
    """

    keypoints1: np.ndarray
    keypoints2: np.ndarray
    results: tuple[Matches, ...]
    options: MatchOptions
    map_hw: tuple[tuple[int, int], tuple[int, int]]
    seconds: dict[str, float]

    def summary(self) -> list[str]:
        """One line per descriptor."""
        n = (self.keypoints1.shape[0], self.keypoints2.shape[0])
        return [r.summary(n, self.options.matcher) for r in self.results]


# ------------------------------------------------------------------------------- reading


def _colour_channels(path: str | os.PathLike) -> int:
    raw = formats._imread_raw(path)  # the project's reader's own decoding
    return 1 if raw.ndim == 2 or raw.shape[2] == 1 else 3


def read_pair(path1: str | os.PathLike, path2: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Two image files as float32 RGB ``(H, W, 3)`` in [0, 1] (grey replicated, alpha dropped;
    :func:`sand_jax.describe.read_checked_image`).

    Raises:
      MatchError: a file that cannot be read or decoded, or a float image outside [0, 1]
        (naming the file and the argument), or one grey image and one colour image.
    """
    channels, images = [], []
    for name, path in (("IMAGE1", path1), ("IMAGE2", path2)):
        try:
            channels.append(_colour_channels(path))
            images.append(read_checked_image(path))
        except (DataError, ImageError) as e:
            text = str(e)
            raise MatchError(f"{name} {os.fspath(path)}: {text}" if os.fspath(path) not in text
                             else f"{name}: {text}") from None
    if channels[0] != channels[1]:
        kind = {1: "1 channel (grey)", 3: "3 channels (colour)"}
        raise MatchError(f"IMAGE1 {os.fspath(path1)} has {kind[channels[0]]} but IMAGE2 {os.fspath(path2)} "
                         f"has {kind[channels[1]]}: give two grey or two colour images")
    return images[0], images[1]


# ---------------------------------------------------------------------------- the maps


def map_hw(hw: tuple[int, int], resolution: float) -> tuple[int, int]:
    """The dense map's ``(H, W)`` of an ``hw`` image at ``resolution`` F: ``round(F H), round(F W)``."""
    if resolution == 1:
        return int(hw[0]), int(hw[1])
    return max(1, int(round(hw[0] * resolution))), max(1, int(round(hw[1] * resolution)))


def to_map(points: np.ndarray, image_hw: tuple[int, int], dense_hw: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` image points ``(x, y)`` -> the same points in a map of ``dense_hw`` covering the
    image (pixel areas aligned: ``(x + 0.5) Wm / W - 0.5``). ``to_map(p, m, i)`` inverts it."""
    points = np.asarray(points, np.float64)
    sx, sy = dense_hw[1] / image_hw[1], dense_hw[0] / image_hw[0]
    return np.stack([(points[:, 0] + 0.5) * sx - 0.5, (points[:, 1] + 0.5) * sy - 0.5], axis=1).astype(np.float32)


def available_memory() -> int:
    """Bytes of memory available now (``MemAvailable`` of ``/proc/meminfo``; elsewhere the free
    physical pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def memory_estimate(
    hw: tuple[int, int], n_dims: int, *, tile: tuple[int, int] | None = None, padding: int = DEFAULT_PADDING
) -> int:
    """Bytes one image's dense map of ``hw`` takes to compute: the ``(H, W, n_dims)`` float32
    map, and the network's activations (untiled: :data:`NETWORK_BYTES_PER_PIXEL` per padded
    pixel, measured; tiled: the stitched encoder maps and one tile's activations)."""
    h, w = int(hw[0]), int(hw[1])
    out = 4 * h * w * int(n_dims)
    padded = (h + 2 * padding) * (w + 2 * padding)
    if tile is None:
        return out + NETWORK_BYTES_PER_PIXEL * padded
    reach = encoder_reach()
    th, tw = min(tile[0], h), min(tile[1], w)
    one_tile = (min(th + 2 * reach, h + 2 * padding)) * (min(tw + 2 * reach, w + 2 * padding))
    return out + STITCHED_BYTES_PER_PIXEL * padded + NETWORK_BYTES_PER_PIXEL * one_tile


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def check_memory(
    hws: Sequence[tuple[int, int]], n_dims: int, options: MatchOptions, available: int
) -> None:
    """Raises :class:`MatchError` when a map of one of the ``hws`` images (at the options'
    resolution and tile) would need more than :data:`MEMORY_HEADROOM` of ``available`` bytes,
    suggesting a ``--tile`` (or ``--resolution``) that would fit."""
    budget = MEMORY_HEADROOM * available
    for name, hw in zip(("IMAGE1", "IMAGE2"), hws):
        mhw = map_hw(hw, options.resolution)
        need = memory_estimate(mhw, n_dims, tile=options.tile, padding=options.padding)
        if need <= budget:
            continue
        size = f"{name} ({hw[1]}x{hw[0]} px"
        size += f", a {mhw[1]}x{mhw[0]} map at --resolution {options.resolution:g})" if options.resolution != 1 else ")"
        hint = ""
        for side in (1024, 512, 256, MIN_TILE):
            if memory_estimate(mhw, n_dims, tile=(side, side), padding=options.padding) <= budget:
                hint = f"; pass --tile {side},{side} (about {_gib(memory_estimate(mhw, n_dims, tile=(side, side), padding=options.padding))})"
                break
        if not hint:
            f = options.resolution * math.sqrt(budget / need) * 0.9
            hint = f"; even tiled it does not fit: pass --resolution {max(f, 0.01):.2f} or smaller"
        raise MatchError(f"{size} needs about {_gib(need)} for its dense map and the network, "
                         f"{_gib(available)} are available{hint}")


def _resize(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if tuple(image.shape[:2]) == tuple(hw):
        return image
    return cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def dense_maps(model: Model, images: Sequence[np.ndarray], options: MatchOptions, *, batch: bool = True) -> list[np.ndarray]:
    """The dense maps ``(Hm, Wm, D)`` float32 of ``images`` ``(H, W, 3)`` at the options'
    resolution (and tile), as the model's run trained them (:meth:`sand_jax.models.Model.dense`).
    Images of one size go through the network in one call when ``batch`` (one compiled
    program, one dispatch)."""
    resized = [_resize(np.asarray(im, np.float32), map_hw(im.shape[:2], options.resolution)) for im in images]
    if options.tile is None and batch and len(resized) > 1 and all(im.shape == resized[0].shape for im in resized):
        return list(model.dense(np.stack(resized), padding=options.padding))
    return [model.dense(im, padding=options.padding, tile=options.tile) for im in resized]


# ---------------------------------------------------------------------------- keypoints


def detect(image: np.ndarray, dense: np.ndarray | None, options: MatchOptions) -> np.ndarray:
    """Keypoints of one image, ``(N, 2)`` float32 ``(x, y)`` in the image's pixels, strongest
    first (``dense``: row-major).

    Args:
      image: ``(H, W, 3)`` float in [0, 1].
      dense: its ``(Hm, Wm, D)`` map at the options' resolution (only ``sand`` reads it).
      options: ``detector``, ``keypoints``, ``stride``.
    """
    h, w = image.shape[:2]
    n = options.keypoints
    if options.detector == "dense":
        ys, xs = np.mgrid[0:h:options.stride, 0:w:options.stride]
        return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    if options.detector == "sand":
        if dense is None:
            raise ValueError("detect: the sand detector needs the image's dense map")
        found = detect_sand(dense, n)
        return to_map(found, dense.shape[:2], (h, w))
    if options.detector == "sift":
        return detect_keypoints(image, max_keypoints=n, detector="sift")
    detector = matching.detect_orb if options.detector == "orb" else matching.detect_gftt
    return matching.keypoint_array(detector(image, max_keypoints=n)[:n])


# The bilinear sampling of sand_jax.matching.describe (sand_jax.sample), compiled as one program
# per (map shape, point bucket): run op by op, its dozen primitives each compile per shape,
# seconds on a loaded 2-core CPU for every new keypoint count.
_sample = jax.jit(sample)


def _bucket(n: int) -> int:
    """Point counts padded to a power of two (>= 256): both images of a pair, and later pairs,
    share one compiled sampler."""
    return max(256, 1 << max(n - 1, 0).bit_length())


def describe_at(dense: np.ndarray, points: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """SAND descriptors ``(N, D)`` float32 at image points ``(N, 2)``: bilinear samples of the
    map (:func:`sand_jax.sample`, as :func:`sand_jax.matching.describe`) at the points scaled
    into it; points outside the map take its border's value."""
    n = points.shape[0]
    if n == 0:
        return np.zeros((0, dense.shape[-1]), np.float32)
    inside = to_map(points, image_hw, dense.shape[:2])
    if not np.all(np.isfinite(inside)):
        raise ValueError("describe_at: points hold non-finite coordinates (NaN or inf)")
    padded = np.zeros((_bucket(n), 2), np.float32)
    padded[:n] = inside
    return np.asarray(_sample(jnp.asarray(dense), padded), np.float32)[:n]


# ----------------------------------------------------------------------- matching, models


def match_descriptors(
    desc1: np.ndarray, desc2: np.ndarray, matcher: str, ratio: float | None = None, *, binary: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(indices (M, 2) int64, scores (M,) float32)`` of a :mod:`sand_jax.matching` matcher."""
    if matcher == "mnn":
        dist, idx = matching.match_mnn(desc1, desc2, binary=binary)
    else:
        fn = matching.match_snn if matcher == "snn" else matching.match_smnn
        dist, idx = fn(desc1, desc2, binary=binary) if ratio is None else fn(desc1, desc2, ratio, binary=binary)
    return np.asarray(idx, np.int64).reshape(-1, 2), np.asarray(dist, np.float32).reshape(-1)


def fit_model(
    points1: np.ndarray, points2: np.ndarray, model: str, *, estimator: str = "magsac", threshold: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """A robust homography or fundamental matrix through matched points.

    Args:
      points1, points2: ``(M, 2)`` matched points, ``M >= MIN_MATCHES[model]``.
      model: ``homography`` or ``fundamental``.
      estimator: ``magsac`` or ``ransac``.
      threshold: inlier threshold, px (reprojection error for H, distance to the epipolar line
        for F).

    Returns:
      ``(matrix (3, 3) float64, inliers (M,) bool)``; an all-NaN matrix and no inliers when
      OpenCV finds none. OpenCV's RNG is seeded 0 first, so a call is repeatable.
    """
    p1 = np.ascontiguousarray(points1, np.float64).reshape(-1, 1, 2)
    p2 = np.ascontiguousarray(points2, np.float64).reshape(-1, 1, 2)
    flag = _ESTIMATOR_FLAGS[estimator]
    cv2.setRNGSeed(0)
    if model == "homography":
        matrix, mask = cv2.findHomography(p1, p2, flag, float(threshold), maxIters=10000, confidence=0.999)
    elif model == "fundamental":
        matrix, mask = cv2.findFundamentalMat(p1, p2, flag, float(threshold), 0.999, 10000)
    else:
        raise ValueError(f"fit_model: model must be homography or fundamental, got {model!r}")
    if matrix is None or mask is None or matrix.shape != (3, 3):
        return np.full((3, 3), np.nan), np.zeros(p1.shape[0], bool)
    return matrix.astype(np.float64), mask.reshape(-1).astype(bool)


def _matches(
    name: str, k1: np.ndarray, k2: np.ndarray, d1: np.ndarray, d2: np.ndarray,
    ok1: np.ndarray, ok2: np.ndarray, options: MatchOptions, *, binary: bool, strict: bool,
    seconds: dict[str, float],
) -> Matches:
    """Match the described rows, then the robust model; ``strict``: too few matches raise."""
    rows1, rows2 = np.flatnonzero(ok1), np.flatnonzero(ok2)
    t = time.perf_counter()
    idx, scores = match_descriptors(d1[rows1], d2[rows2], options.matcher, options.ratio, binary=binary)
    seconds["match"] = seconds.get("match", 0.0) + time.perf_counter() - t
    idx = np.stack([rows1[idx[:, 0]], rows2[idx[:, 1]]], axis=1) if idx.shape[0] else idx
    p1, p2 = k1[idx[:, 0]], k2[idx[:, 1]]
    need = MIN_MATCHES[options.model]
    matrix, inliers, note = np.full((3, 3), np.nan), np.zeros(idx.shape[0], bool), ""
    if options.model != "none":
        if idx.shape[0] < need:
            note = f"{idx.shape[0]} matches, a {options.model} needs at least {need}"
            if strict:
                raise MatchError(f"too few matches for the model: {name} found {idx.shape[0]} "
                                 f"({options.matcher}), a {options.model} needs at least {need}")
        else:
            t = time.perf_counter()
            matrix, inliers = fit_model(p1, p2, options.model, estimator=options.estimator,
                                        threshold=options.threshold)
            seconds["model"] = seconds.get("model", 0.0) + time.perf_counter() - t
            if not np.all(np.isfinite(matrix)):
                note = f"the {options.estimator} estimator found none"
    return Matches(name, p1.astype(np.float32), p2.astype(np.float32), idx.astype(np.int64), scores,
                   inliers, options.model, matrix, (int(ok1.sum()), int(ok2.sum())), note)


def match_pair(
    model: Model,
    image1: np.ndarray,
    image2: np.ndarray,
    options: MatchOptions = MatchOptions(),
    *,
    memory_limit: int | None = None,
) -> PairMatches:
    """Keypoints, SAND descriptors, matches and a robust model of two images (module docstring).

    Args:
      model: the network (:func:`sand_jax.models.load_model_spec`, or
        :meth:`sand_jax.models.Model.from_variables`), its descriptors as its run trained them.
      image1, image2: ``(H, W, 3)`` float32 in [0, 1] (sizes may differ).
      options: :class:`MatchOptions`.
      memory_limit: bytes the maps may use (:func:`check_memory`); None: not checked.

    Returns:
      :class:`PairMatches`.

    Raises:
      MatchError: bad options, images that are not ``(H, W, 3)``, maps that would not fit
        ``memory_limit`` (before computing), fewer keypoints than the model needs matches
        (before computing the maps, for the detectors that do not read them), fewer SAND
        matches than the model needs.
    """
    options.check()
    images = [np.asarray(image1), np.asarray(image2)]
    for name, im in zip(("image1", "image2"), images):
        if im.ndim != 3 or im.shape[2] != 3 or min(im.shape[:2]) < 1:
            raise MatchError(f"{name} must be (H, W, 3), got shape {im.shape}")
        mhw = map_hw(im.shape[:2], options.resolution)
        if min(mhw) < MIN_MAP_SIDE:
            raise MatchError(f"{name}: its {mhw[1]}x{mhw[0]} map at --resolution {options.resolution:g} is "
                             f"smaller than {MIN_MAP_SIDE} px on a side")
    n_dims = model.n_dims
    if memory_limit is not None:
        check_memory([im.shape[:2] for im in images], n_dims, options, memory_limit)
        both = 2 * max(memory_estimate(map_hw(im.shape[:2], options.resolution), n_dims, padding=options.padding)
                       for im in images)
        batch = both <= MEMORY_HEADROOM * memory_limit
    else:
        batch = True
    seconds: dict[str, float] = {}
    need = MIN_MATCHES[options.model]
    if options.detector != "sand":
        # Keypoints that need no map first: too few of them for the model fail before the network runs.
        t = time.perf_counter()
        k1, k2 = (detect(im, None, options) for im in images)
        seconds["detect"] = time.perf_counter() - t
        if min(k1.shape[0], k2.shape[0]) < need:
            raise MatchError(f"too few matches for the model: {k1.shape[0]} / {k2.shape[0]} keypoints "
                             f"({options.detector}) give at most {min(k1.shape[0], k2.shape[0])} matches, "
                             f"a {options.model} needs at least {need}")
    t = time.perf_counter()
    maps = dense_maps(model, images, options, batch=batch)
    seconds["features"] = time.perf_counter() - t
    if options.detector == "sand":
        t = time.perf_counter()
        k1, k2 = (detect(im, d, options) for im, d in zip(images, maps))
        seconds["detect"] = time.perf_counter() - t
    t = time.perf_counter()
    d1, d2 = (describe_at(d, k, im.shape[:2]) for d, k, im in zip(maps, (k1, k2), images))
    seconds["describe"] = time.perf_counter() - t
    all1, all2 = np.ones(k1.shape[0], bool), np.ones(k2.shape[0], bool)
    results = [_matches("SAND", k1, k2, d1, d2, all1, all2, options, binary=False, strict=True, seconds=seconds)]
    for name in options.compare:
        method = baselines.SIFT() if name == "sift" else baselines.ORB()
        t = time.perf_counter()
        (v1, ok1), (v2, ok2) = method.describe(images[0], k1), method.describe(images[1], k2)
        seconds[f"describe_{name}"] = time.perf_counter() - t
        results.append(_matches(method.name, k1, k2, v1, v2, ok1, ok2, options, binary=method.binary,
                                strict=False, seconds=seconds))
    return PairMatches(k1, k2, tuple(results), options, (maps[0].shape[:2], maps[1].shape[:2]), seconds)


# ------------------------------------------------------------------------------- outputs


def _stem(m: Matches) -> str:
    return "matches" if m.descriptor == "SAND" else f"matches_{m.descriptor.lower()}"


def check_output_dir(out_dir: str | os.PathLike, *, force: bool = False) -> None:
    """Raises :class:`MatchError` when ``out_dir`` is a file, or a folder that holds anything
    and ``force`` is off (nothing a user saved there is overwritten without asking)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise MatchError(f"--out {os.fspath(out_dir)} is a file, not a folder")
    if out.is_dir() and not force:
        entries = sum(1 for _ in out.iterdir())
        if entries:
            raise MatchError(f"--out {os.fspath(out_dir)} exists and is not empty ({entries} "
                             f"entr{'y' if entries == 1 else 'ies'}); pass --force to write into it")


def output_names(options: MatchOptions) -> list[str]:
    """The files :func:`write_outputs` writes into the output folder."""
    names = ["matches.jpg", "matches.npz"]
    for c in options.compare:
        names += [f"matches_{c}.jpg", f"matches_{c}.npz"]
    return names + (["compare.jpg"] if options.compare else [])


def _jpeg(path: Path, image: np.ndarray, quality: int = 90) -> None:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"cannot encode {path} as JPEG")
    write_bytes_atomic(path, data.tobytes())


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def write_outputs(
    out_dir: str | os.PathLike, result: PairMatches, image1: np.ndarray, image2: np.ndarray, *, quality: int = 90
) -> list[Path]:
    """Writes ``matches.jpg`` (the images side by side, inlier lines green, outliers red) and
    ``matches.npz`` (``points1``, ``points2`` (M, 2), ``scores`` (M,), ``inliers`` (M,),
    ``matrix`` (3, 3), ``model``, ``indices`` (M, 2), ``keypoints1``, ``keypoints2``,
    ``descriptor``, ``matcher``, ``map_hw`` (2, 2)) for SAND, the same as ``matches_<name>.*``
    per compared descriptor and ``compare.jpg`` (one labelled row per descriptor). Every file is
    written whole or not at all (:mod:`sand_jax.atomic`). Returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = (result.keypoints1.shape[0], result.keypoints2.shape[0])
    written, rows = [], []
    for m in result.results:
        picture = match_picture(image1, image2, m.points1, m.points2, m.inliers)
        label = m.summary(n, result.options.matcher).split(", " + m.model + " ")[0]
        row = labelled(picture, label)
        rows.append(row)
        stem = _stem(m)
        _jpeg(out / f"{stem}.jpg", row, quality)
        arrays = {
            "points1": m.points1, "points2": m.points2, "scores": m.scores, "inliers": m.inliers,
            "matrix": m.matrix, "model": np.array(m.model), "indices": m.indices,
            "keypoints1": result.keypoints1, "keypoints2": result.keypoints2,
            "descriptor": np.array(m.descriptor), "matcher": np.array(result.options.matcher),
            "map_hw": np.array(result.map_hw, np.int64),
        }
        write_bytes_atomic(out / f"{stem}.npz", _npz_bytes(arrays))
        written += [out / f"{stem}.jpg", out / f"{stem}.npz"]
    if len(rows) > 1:
        _jpeg(out / "compare.jpg", mosaic(rows, columns=1), quality)
        written.append(out / "compare.jpg")
    return written
