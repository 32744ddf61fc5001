"""Hand-crafted baselines computed with OpenCV: ORB, SIFT, RootSIFT and raw colour patches at given
points, and the StereoBM / StereoSGBM disparity estimators.

Every descriptor baseline is an object with

* ``describe(image, points) -> (values (M, D), valid (M,))``: descriptors at ``(x, y)`` points
  (x right, y down, pixel centres at integers);
* ``dense(image) -> (values (H, W, D), valid (H, W))``: the same descriptor at every pixel;
* ``binary``: True when ``values`` are packed bits compared by Hamming distance
  (:func:`sand_jax.evaluation.metrics.hamming`), False for float vectors compared by Euclidean distance.

Sub-pixel points. OpenCV's ORB and SIFT descriptors are centred on ``cvRound(pt)``, so both are
computed at the *rounded* points; raw patches are sampled bilinearly at the exact points.

Dropped keypoints. ``compute`` silently drops keypoints it cannot describe (ORB: within about
``edge_threshold`` pixels of the border) and may reorder the rest. Here the image is first
padded by reflection (``BORDER_REFLECT_101``) far enough that no in-image point is dropped, and
each keypoint carries its row index in ``class_id``; whatever OpenCV still drops (points outside
the image, a future OpenCV change) comes back with ``valid = False`` and zero descriptors, so a
caller can mask it instead of silently misaligning rows.

Orientation. Descriptors at given points are upright (``angle = 0``), like the dense learned
features, which are not rotation invariant either.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np

__all__ = [
    "ORB",
    "SIFT",
    "Patches",
    "RootSIFT",
    "StereoResult",
    "pixel_grid",
    "stereo_bm",
    "stereo_sgbm",
    "to_gray_uint8",
    "to_rgb_float",
]


# ------------------------------------------------------------------------------- helpers


def _check_image(name: str, image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] in (1, 3):
        return image
    if image.ndim == 2:
        return image
    raise ValueError(f"{name}: image must be (H, W), (H, W, 1) or (H, W, 3), got shape {image.shape}")


def to_rgb_float(image: np.ndarray) -> np.ndarray:
    """``(H, W)``, ``(H, W, 1|3)`` uint8 or float in [0, 1] -> float32 ``(H, W, 3)`` in [0, 1]."""
    image = _check_image("to_rgb_float", image)
    x = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
    if x.ndim == 2:
        x = x[..., None]
    if x.shape[-1] == 1:
        x = np.repeat(x, 3, axis=-1)
    return x


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """``(H, W)``, ``(H, W, 1|3)`` uint8 or float RGB in [0, 1] -> uint8 ``(H, W)`` grey."""
    image = _check_image("to_gray_uint8", image)
    if image.dtype != np.uint8:
        image = np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[-1] == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(image.reshape(image.shape[0], image.shape[1]))


def pixel_grid(hw: tuple[int, int]) -> np.ndarray:
    """Every pixel centre of an ``(H, W)`` image as float32 ``(H * W, 2)`` points, row-major."""
    h, w = int(hw[0]), int(hw[1])
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


def _check_points(name: str, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name}: points must be (M, 2) (x, y), got shape {points.shape}")
    return points


def _compute_at(
    extractor: cv2.Feature2D,
    gray: np.ndarray,
    points: np.ndarray,
    *,
    size: float,
    pad: int,
    n_bytes: int,
    dtype: type,
) -> tuple[np.ndarray, np.ndarray]:
    """Runs ``extractor.compute`` at the rounded ``points`` of the reflect-padded image.

    Returns ``(values (M, n_bytes), valid (M,))``; rows OpenCV dropped are zero and invalid.
    """
    h, w = gray.shape
    m = points.shape[0]
    values = np.zeros((m, n_bytes), dtype)
    valid = np.zeros((m,), bool)
    if m == 0:
        return values, valid
    rounded = np.rint(points).astype(np.int64)
    inside = (
        (rounded[:, 0] >= 0) & (rounded[:, 0] < w) & (rounded[:, 1] >= 0) & (rounded[:, 1] < h)
    )
    padded = cv2.copyMakeBorder(gray, pad, pad, pad, pad, cv2.BORDER_REFLECT_101)
    idx = np.flatnonzero(inside)
    keypoints = [
        cv2.KeyPoint(float(rounded[i, 0] + pad), float(rounded[i, 1] + pad), size, 0.0, 0.0, 0, int(i))
        for i in idx
    ]
    if not keypoints:
        return values, valid
    kept, desc = extractor.compute(padded, keypoints)
    if desc is None or len(kept) == 0:
        return values, valid
    rows = np.array([k.class_id for k in kept], np.int64)
    values[rows] = desc
    valid[rows] = True
    return values, valid


# ---------------------------------------------------------------------------- descriptors


@dataclasses.dataclass(frozen=True)
class ORB:
    """Upright ORB (rBRIEF) descriptors, 32 bytes = 256 bits, compared by Hamming distance.

    Attributes:
      patch_size: ORB's ``patchSize`` (and ``edgeThreshold``), in pixels.
    """

    patch_size: int = 31
    binary: bool = dataclasses.field(default=True, init=False)
    name: str = dataclasses.field(default="ORB", init=False)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(uint8 (M, 32), valid (M,))``."""
        points = _check_points("ORB.describe", points)
        gray = to_gray_uint8(image)
        orb = cv2.ORB_create(edgeThreshold=self.patch_size, patchSize=self.patch_size)
        # A margin of twice the patch covers ORB's border filter and its rotated pattern.
        return _compute_at(
            orb, gray, points, size=float(self.patch_size), pad=2 * self.patch_size + 2,
            n_bytes=32, dtype=np.uint8,
        )

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])`` -> ``(uint8 (H, W, 32), valid (H, W))``."""
        h, w = np.asarray(image).shape[:2]
        values, valid = self.describe(image, pixel_grid((h, w)))
        return values.reshape(h, w, -1), valid.reshape(h, w)


@dataclasses.dataclass(frozen=True)
class SIFT:
    """Upright SIFT descriptors at a fixed keypoint size, L2-normalised (128 floats).

    Attributes:
      size: OpenCV keypoint diameter in pixels. SIFT's 4x4 histogram cells are
        ``1.5 * size`` pixels wide (OpenCV's ``SIFT_DESCR_SCL_FCTR * size / 2``), so the default
        5 gives a 30 px window, about ORB's 31 px patch.
    """

    size: float = 5.0
    binary: bool = dataclasses.field(default=False, init=False)
    name: str = dataclasses.field(default="SIFT", init=False)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(float32 (M, 128), valid (M,))``."""
        points = _check_points("SIFT.describe", points)
        gray = to_gray_uint8(image)
        # OpenCV reads a radius of 1.5 * size * sqrt(2) * 5 / 2 (the rotated window): pad past it.
        pad = int(np.ceil(5.4 * self.size)) + 2
        values, valid = _compute_at(
            cv2.SIFT_create(), gray, points, size=float(self.size), pad=pad,
            n_bytes=128, dtype=np.float32,
        )
        norm = np.linalg.norm(values, axis=1, keepdims=True)
        values = np.where(norm > 0, values / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
        return values, valid

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])`` -> ``(float32 (H, W, 128), valid (H, W))``."""
        h, w = np.asarray(image).shape[:2]
        values, valid = self.describe(image, pixel_grid((h, w)))
        return values.reshape(h, w, -1), valid.reshape(h, w)


@dataclasses.dataclass(frozen=True)
class RootSIFT:
    """Upright RootSIFT descriptors at a fixed keypoint size (128 floats, unit L2 norm).

    Arandjelovic and Zisserman, "Three things everyone should know to improve object
    retrieval", CVPR 2012: the SIFT vector ``v`` (OpenCV's, non-negative) is L1-normalised and
    square-rooted elementwise, ``sqrt(v / sum(v))``, so that the Euclidean distance of two
    RootSIFT vectors compares the SIFT histograms by the Hellinger kernel. The SIFT vector is
    :class:`SIFT`'s at the same ``size`` (the same rounded points, padding and validity).

    Attributes:
      size: OpenCV keypoint diameter in pixels (see :class:`SIFT`).
    """

    size: float = 5.0
    binary: bool = dataclasses.field(default=False, init=False)
    name: str = dataclasses.field(default="RootSIFT", init=False)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(float32 (M, 128), valid (M,))``."""
        points = _check_points("RootSIFT.describe", points)
        values, valid = SIFT(size=self.size).describe(image, points)
        # SIFT's L2 normalisation is a positive scale per row, which the L1 step removes.
        total = values.astype(np.float64).sum(axis=1, keepdims=True)
        root = np.sqrt(np.where(total > 0, values / np.maximum(total, 1e-300), 0.0))
        return root.astype(np.float32), valid

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])`` -> ``(float32 (H, W, 128), valid (H, W))``."""
        h, w = np.asarray(image).shape[:2]
        values, valid = self.describe(image, pixel_grid((h, w)))
        return values.reshape(h, w, -1), valid.reshape(h, w)


def bilinear(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image (H, W, C)`` at ``points (..., 2)`` -> ``(..., C)`` float32.

    Coordinates are clamped to the image (border replication), as :func:`sand_jax.sample`.
    """
    image = np.asarray(image, np.float32)
    if image.ndim != 3:
        raise ValueError(f"bilinear: image must be (H, W, C), got shape {image.shape}")
    points = np.asarray(points, np.float32)
    if points.shape[-1:] != (2,):
        raise ValueError(f"bilinear: points must be (..., 2), got shape {points.shape}")
    h, w, _ = image.shape
    x = np.clip(points[..., 0], 0, w - 1)
    y = np.clip(points[..., 1], 0, h - 1)
    x0 = np.clip(np.floor(x), 0, max(w - 2, 0)).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, max(h - 2, 0)).astype(np.int64)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Patches:
    """Raw colour patches: the ``size x size`` RGB neighbourhood (values in [0, 1]) flattened
    to ``3 * size**2`` floats, compared by Euclidean distance. Sampled bilinearly at the exact
    sub-pixel point, border pixels replicated, so every point is valid.

    Attributes:
      size: odd patch side in pixels.
    """

    size: int = 7
    binary: bool = dataclasses.field(default=False, init=False)
    name: str = dataclasses.field(default="patches", init=False)

    def __post_init__(self):
        if self.size < 1 or self.size % 2 != 1:
            raise ValueError(f"Patches: size must be a positive odd number, got {self.size}")

    def _offsets(self) -> np.ndarray:
        r = self.size // 2
        dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
        return np.stack([dx.ravel(), dy.ravel()], axis=1).astype(np.float32)  # (size^2, 2)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(float32 (M, 3 size^2), valid (M,))``."""
        points = _check_points("Patches.describe", points)
        rgb = to_rgb_float(image)
        grid = points[:, None, :] + self._offsets()[None]  # (M, size^2, 2)
        values = bilinear(rgb, grid).reshape(points.shape[0], -1)
        return values, np.ones((points.shape[0],), bool)

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])`` -> ``(float32 (H, W, 3 size^2), valid (H, W))``."""
        rgb = to_rgb_float(image)
        h, w, _ = rgb.shape
        r = self.size // 2
        padded = np.pad(rgb, ((r, r), (r, r), (0, 0)), mode="edge")
        # Channel order matches describe(): offsets row-major over (dy, dx), then RGB.
        shifts = [padded[r + dy : r + dy + h, r + dx : r + dx + w] for dx, dy in self._offsets().astype(int)]
        return np.concatenate(shifts, axis=-1), np.ones((h, w), bool)


# --------------------------------------------------------------------------------- stereo


class StereoResult(NamedTuple):
    """A disparity estimate for the left image of a rectified pair.

    Attributes:
      disparity: ``(H, W)`` float32, ``x_right = x_left - disparity``.
      valid: ``(H, W)`` bool: False where the method gave no estimate.
    """

    disparity: np.ndarray
    valid: np.ndarray


def _check_stereo(left: np.ndarray, right: np.ndarray, num_disparities: int, block_size: int):
    left, right = to_gray_uint8(left), to_gray_uint8(right)
    if left.shape != right.shape:
        raise ValueError(f"stereo: left {left.shape} and right {right.shape} differ in shape")
    if num_disparities < 16 or num_disparities % 16:
        raise ValueError(f"stereo: num_disparities must be a positive multiple of 16, got {num_disparities}")
    if block_size < 1 or block_size % 2 != 1:
        raise ValueError(f"stereo: block_size must be odd, got {block_size}")
    return left, right


def _from_fixed_point(raw: np.ndarray) -> StereoResult:
    disparity = raw.astype(np.float32) / 16.0  # OpenCV returns 4 fractional bits
    valid = raw >= 0  # invalid pixels are (minDisparity - 1) * 16 = -16
    return StereoResult(np.where(valid, disparity, np.nan).astype(np.float32), valid)


def stereo_bm(
    left: np.ndarray, right: np.ndarray, *, num_disparities: int = 64, block_size: int = 9
) -> StereoResult:
    """OpenCV block matching (``cv2.StereoBM``) with the settings of OpenCV's
    ``samples/cpp/stereo_match.cpp`` (prefilter cap 31, texture threshold 10, uniqueness 15,
    speckle window 100 / range 32, left-right tolerance 1).

    Args:
      left, right: ``(H, W[, 3])`` rectified images, uint8 or float in [0, 1].
      num_disparities: disparities searched, ``[0, num_disparities)``; a multiple of 16.
      block_size: odd SAD window side (5..255).
    """
    left, right = _check_stereo(left, right, num_disparities, block_size)
    bm = cv2.StereoBM_create(numDisparities=num_disparities, blockSize=max(block_size, 5))
    bm.setPreFilterCap(31)
    bm.setTextureThreshold(10)
    bm.setUniquenessRatio(15)
    bm.setSpeckleWindowSize(100)
    bm.setSpeckleRange(32)
    bm.setDisp12MaxDiff(1)
    return _from_fixed_point(bm.compute(left, right))


def stereo_sgbm(
    left: np.ndarray, right: np.ndarray, *, num_disparities: int = 64, block_size: int = 5
) -> StereoResult:
    """OpenCV semi-global block matching (``cv2.StereoSGBM``, mode SGBM) with the settings of
    OpenCV's ``stereo_match.cpp``: ``P1 = 8 * cn * b^2``, ``P2 = 32 * cn * b^2`` on the grey
    image (cn = 1), prefilter cap 63, uniqueness 10, speckle window 100 / range 32,
    left-right tolerance 1.

    Args:
      left, right: ``(H, W[, 3])`` rectified images, uint8 or float in [0, 1].
      num_disparities: disparities searched, ``[0, num_disparities)``; a multiple of 16.
      block_size: odd matching window side.
    """
    left, right = _check_stereo(left, right, num_disparities, block_size)
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=block_size,
        P1=8 * block_size**2,
        P2=32 * block_size**2,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=32,
    )
    return _from_fixed_point(sgbm.compute(left, right))


def fill_background(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The KITTI stereo devkit's background interpolation of a semi-dense disparity map, with
    which the benchmark scores methods that leave pixels unpredicted at 100 % density.

    Per row, each interior run of invalid pixels (valid pixels on both sides) takes the smaller
    of its two neighbours' disparities (the background side of an occlusion); the runs at the
    row's ends take the nearest valid value in the row. The empty rows above the first row with an
    estimate take that row, those below the last one take the last (the devkit extrapolates each
    column up and down); empty rows between two rows with estimates stay NaN, as in the devkit,
    where they count as errors.

    Args:
      disparity: ``(H, W)`` float disparities (values at invalid pixels are ignored).
      valid: ``(H, W)`` bool, True where ``disparity`` is an estimate.
    Returns:
      ``(H, W)`` float32, ``disparity`` at valid pixels and the interpolation elsewhere.
    """
    disparity, valid = np.asarray(disparity), np.asarray(valid)
    if disparity.ndim != 2 or valid.shape != disparity.shape or valid.dtype != bool:
        raise ValueError(f"fill_background: needs (H, W) disparity and bool valid of that shape, got "
                         f"{disparity.shape} {disparity.dtype} and {valid.shape} {valid.dtype}")
    if not np.all(np.isfinite(disparity[valid])):
        raise ValueError("fill_background: disparity is not finite at some valid pixels")
    out = np.where(valid, disparity, np.nan).astype(np.float32)
    filled_row = valid.any(axis=1)
    for v in np.flatnonzero(filled_row):
        cols = np.flatnonzero(valid[v])
        row = out[v]
        # Interior runs: between consecutive valid columns a < b with a gap, min of the two ends.
        gaps = np.flatnonzero(np.diff(cols) > 1)
        for a, b in zip(cols[gaps], cols[gaps + 1]):
            row[a + 1:b] = min(row[a], row[b])
        row[:cols[0]] = row[cols[0]]
        row[cols[-1] + 1:] = row[cols[-1]]
    rows = np.flatnonzero(filled_row)
    if rows.size:
        out[:rows[0]] = out[rows[0]]
        out[rows[-1] + 1:] = out[rows[-1]]
    return out
