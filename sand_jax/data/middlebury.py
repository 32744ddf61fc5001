"""The Middlebury 2014 'motorcycle' pair bundled with scikit-image, as evaluation records.

EVALUATION ONLY: this pair is the project's held-out real-data benchmark. Never train on it
(``sources.build_source`` refuses to).

``skimage.data.stereo_motorcycle()`` returns the left and right images (500 x 741) and the left
image's disparity. Checked facts about the bundled data (skimage 0.26):
- pixels without ground truth are ``inf`` (the docstring says NaN; both are treated invalid);
- the match of left pixel ``(x, y)`` is right pixel ``(x - d, y)`` (checked by photo-
  consistency: this sign gives a mean colour error of 0.03 against 0.19 for ``x + d``);
- the GT also labels left pixels that are occluded in the right image; those are dropped with
  the z-buffer test of :func:`sand_jax.geometry.disparity_correspondences` (depth
  ``~ 1 / (d + doffs)``, ``doffs = 31.086`` px for this resolution, from the docstring).

Scaling: images are resized to ``round(H * scale) x round(W * scale)`` (``cv2.INTER_AREA``
when shrinking) and points are mapped with the pixel-centre convention of
:func:`sand_jax.geometry.scale_points`, ``x' = (x + 0.5) * W' / W - 0.5``; disparities scale
by ``W' / W``, consistently with it. Ground truth is sampled at the original resolution's
pixel centres (never from a resized disparity map, which would blend invalid pixels), so
the scaled points are sub-pixel.
"""

from __future__ import annotations

import functools

import numpy as np

from sand_jax.data.record import PairRecord, as_rgb_float, make_record, rescale_pair
from sand_jax.geometry import disparity_correspondences

__all__ = ["MIDDLEBURY_DOFFS", "MiddleburySource", "middlebury_pairs"]

MIDDLEBURY_DOFFS = 31.086  # Principal point difference of the bundled (4x down-sampled) pair.


@functools.lru_cache(maxsize=2)
def _load(include_occluded: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import skimage.data  # Deferred: importing the library does no I/O.

    left, right, disparity = skimage.data.stereo_motorcycle()
    matches = disparity_correspondences(
        disparity, occlusion_radius=None if include_occluded else 1, depth_tolerance=0.03,
        disparity_offset=MIDDLEBURY_DOFFS,
    )
    left = as_rgb_float(left, "stereo_motorcycle left")
    right = as_rgb_float(right, "stereo_motorcycle right")
    for a in (left, right, matches):
        a.setflags(write=False)
    return left, right, matches


class MiddleburySource:
    """EVALUATION ONLY. The motorcycle pair in both directions (implements ``PairSource``).

    Index ``2k`` is left->right (``c2 = (x - d, y)``), ``2k + 1`` right->left (images swapped,
    the very same matches reversed). Both use points drawn with
    ``np.random.default_rng([seed, k])`` from the valid, non-occluded GT pixels whose match is
    inside the other image. ``len()`` is 2.

    Args:
      scale: image resize factor (see the module docstring for the coordinate convention).
      n_positives: matches per record (a random subset of the available ones).
      include_occluded: keep the GT pixels that the right image does not see (every pixel
        with a disparity whose match is inside the image), as a protocol that scores
        wherever the ground truth has a value does.
      margin: keep only matches at least this many pixels (after scaling) inside both images.
    """

    def __init__(self, *, scale: float = 0.5, n_positives: int = 4096,
                 include_occluded: bool = False, margin: float = 0.0) -> None:
        if not (0 < scale <= 4):
            raise ValueError(f"scale must be in (0, 4]; got {scale}")
        if n_positives < 1:
            raise ValueError(f"n_positives must be >= 1; got {n_positives}")
        if not 0 <= margin < 100:
            raise ValueError(f"margin must be in [0, 100) px; got {margin}")
        self.scale = float(scale)
        self.n_positives = int(n_positives)
        self.include_occluded = bool(include_occluded)
        self.margin = float(margin)

    def __len__(self) -> int:
        return 2

    def get(self, seed: int, index: int) -> PairRecord:
        image1, image2, scaled = rescale_pair(*_load(self.include_occluded), self.scale)
        if self.margin > 0:
            h, w = image1.shape[:2]
            inside = np.all((scaled >= self.margin) & (scaled <= np.array([w, h, w, h]) - 1 - self.margin), axis=1)
            scaled = scaled[inside]
        rng = np.random.default_rng([seed, index // 2])
        if index % 2 == 1:
            image1, image2 = image2, image1
            scaled = scaled[:, [2, 3, 0, 1]]
        return make_record(rng, image1, image2, scaled, self.n_positives)


def middlebury_pairs(
    *, scale: float = 0.5, n_positives: int = 4096, seed: int = 0
) -> list[PairRecord]:
    """EVALUATION ONLY. ``[left->right, right->left]`` records of the motorcycle pair.

    Both records carry the same ``n_positives`` matches (reversed in the second). Images are
    ``(round(500 * scale), round(741 * scale), 3)`` float32.
    """
    source = MiddleburySource(scale=scale, n_positives=n_positives)
    return [source.get(seed, 0), source.get(seed, 1)]
