"""The one training/evaluation record every correspondence source produces.

A record is an image pair with sparse ground-truth correspondences, padded to a fixed count so
that batches of records have static shapes under ``jax.jit``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

# OpenCV at module level: importing this module runs sand_jax/data/__init__.py, whose readers
# load it anyway, so deferring it here saved nothing.
import cv2
import numpy as np

from sand_jax.geometry import in_image_mask, scale_points


class PairRecord(NamedTuple):
    """Two images and their correspondences.

    Attributes:
      image1: ``(H, W, 3)`` float32 in [0, 1].
      image2: ``(H, W, 3)`` float32 in [0, 1], same size as ``image1``.
      matches: ``(N, 4)`` float32 rows ``(x1, y1, x2, y2)``: sub-pixel points, x right, y down,
        pixel centres at integers. Rows where ``valid`` is False are padding (zeros).
      valid: ``(N,)`` bool.
      num_available: how many correspondences the source had before capping to ``N``.
    """

    image1: np.ndarray
    image2: np.ndarray
    matches: np.ndarray
    valid: np.ndarray
    num_available: int


class PairSource(Protocol):
    """A deterministic, lazy source of records.

    ``get(seed, index)`` must depend only on its arguments (and the source's configuration), so
    that training can resume exactly: the record for global sample ``index`` of a run with
    ``seed`` is the same whenever it is asked for.
    """

    def __len__(self) -> int:
        """The number of distinct underlying pairs (indices wrap around modulo this)."""
        ...

    def get(self, seed: int, index: int) -> PairRecord:
        ...


def pad_matches(
    rng: np.random.Generator, matches: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """Caps ``matches (M, 4)`` to a random subset of at most ``n`` rows and pads to ``n``.

    Returns ``(matches (n, 4) float32, valid (n,) bool, M)``.
    """
    matches = np.asarray(matches, dtype=np.float32).reshape(-1, 4)
    available = matches.shape[0]
    if available > n:
        matches = matches[np.sort(rng.choice(available, size=n, replace=False))]
    out = np.zeros((n, 4), np.float32)
    valid = np.zeros((n,), bool)
    out[: matches.shape[0]] = matches
    valid[: matches.shape[0]] = True
    return out, valid, available


class DataError(ValueError):
    """Bad or missing input data; the message names the file, key or shape at fault."""


def as_rgb_float(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Converts ``(H, W)``, ``(H, W, 1|3|4)`` uint8/uint16/bool/float images to float32 RGB.

    Integer images are divided by their dtype's maximum; grey is replicated to three channels
    and alpha is dropped. Float images are only clipped to [0, 1]. ``name`` goes into errors.
    """
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or min(image.shape[:2]) < 1:
        raise DataError(f"{name}: expected an (H, W), (H, W, 3) or (H, W, 4) image; got shape {image.shape}")
    image = image[:, :, :3]
    if image.dtype == bool:
        return image.astype(np.float32)
    if np.issubdtype(image.dtype, np.integer):
        return (image.astype(np.float32) / np.float32(np.iinfo(image.dtype).max)).astype(np.float32)
    if not np.issubdtype(image.dtype, np.floating):
        raise DataError(f"{name}: unsupported image dtype {image.dtype}")
    return np.clip(image.astype(np.float32), 0.0, 1.0)


def random_crop(
    rng: np.random.Generator,
    image1: np.ndarray,
    image2: np.ndarray,
    matches: np.ndarray,
    crop_hw: tuple[int, int],
    *,
    min_positives: int = 0,
    max_tries: int = 1,
    name: str = "image",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops the same random ``crop_hw`` window from both ``(H, W, C)`` images.

    ``matches (M, 4)`` are shifted into the window and those leaving either crop are dropped.
    The same window is used in both images because the sources' pairs are near-aligned views,
    so it keeps most matches. A window keeping fewer than ``min_positives`` matches is redrawn,
    up to ``max_tries`` draws in all (the last is returned). Raises :class:`DataError` naming
    ``name`` if the images are smaller than the crop.
    """
    ch, cw = int(crop_hw[0]), int(crop_hw[1])
    h, w = image1.shape[:2]
    if image2.shape[:2] != (h, w):
        raise DataError(f"{name}: pair images differ in size: {image1.shape} vs {image2.shape}")
    if ch > h or cw > w or ch < 1 or cw < 1:
        raise DataError(f"crop {ch}x{cw} does not fit {name} ({h}x{w})")
    matches = np.asarray(matches, np.float64).reshape(-1, 4)
    for _ in range(max(1, max_tries)):
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        m = matches - np.array([x0, y0, x0, y0], np.float64)
        keep = (
            (m[:, 0] >= 0) & (m[:, 0] <= cw - 1) & (m[:, 1] >= 0) & (m[:, 1] <= ch - 1)
            & (m[:, 2] >= 0) & (m[:, 2] <= cw - 1) & (m[:, 3] >= 0) & (m[:, 3] <= ch - 1)
        )
        if keep.sum() >= min_positives:
            break
    return image1[y0 : y0 + ch, x0 : x0 + cw], image2[y0 : y0 + ch, x0 : x0 + cw], m[keep]


def make_record(
    rng: np.random.Generator, image1: np.ndarray, image2: np.ndarray, matches: np.ndarray, n: int
) -> PairRecord:
    """Builds a :class:`PairRecord`, capping/padding ``matches (M, 4)`` to ``n`` rows.

    Images must already be float32 ``(H, W, 3)`` of one size (see :func:`as_rgb_float`).
    """
    if image1.shape != image2.shape or image1.ndim != 3 or image1.shape[2] != 3:
        raise DataError(f"pair images must both be (H, W, 3); got {image1.shape} and {image2.shape}")
    if n < 1:
        raise ValueError(f"n_positives must be >= 1; got {n}")
    out, valid, available = pad_matches(rng, matches, n)

    def own(image: np.ndarray) -> np.ndarray:
        # Records are the caller's to modify: never hand out a cached, read-only array.
        image = np.ascontiguousarray(image, np.float32)
        return image if image.flags.writeable else image.copy()

    return PairRecord(
        own(image1),
        own(image2),
        out,
        valid,
        int(available),
    )


def rescale_pair(
    image1: np.ndarray, image2: np.ndarray, matches: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resizes both images by ``scale`` and maps ``matches (M, 4)`` consistently.

    The new size is ``round(H * scale) x round(W * scale)``; points map with the pixel-centre
    rule ``x' = (x + 0.5) * W' / W - 0.5`` (:func:`sand_jax.geometry.scale_points`), and
    matches that leave either resized image are dropped. Shrinking uses ``cv2.INTER_AREA``.
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0; got {scale}")
    h, w = image1.shape[:2]
    hw = (max(1, round(h * scale)), max(1, round(w * scale)))
    if hw == (h, w):
        return image1, image2, np.asarray(matches, np.float64).reshape(-1, 4)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = [cv2.resize(im, (hw[1], hw[0]), interpolation=interp) for im in (image1, image2)]
    matches = np.asarray(matches, np.float64).reshape(-1, 4)
    c1 = scale_points(matches[:, :2], (h, w), hw)
    c2 = scale_points(matches[:, 2:], (h, w), hw)
    keep = in_image_mask(c1, hw) & in_image_mask(c2, hw)
    return resized[0], resized[1], np.concatenate([c1[keep], c2[keep]], axis=1)
