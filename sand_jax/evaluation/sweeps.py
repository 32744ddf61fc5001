"""Robustness sweeps: image pairs under one controlled change of growing strength.

A sweep holds a photo's first view fixed and changes one thing about the second, step by step,
so that a descriptor's score can be read against the strength of that change (the curves of
Mikolajczyk and Schmid, PAMI 2005, and of every descriptor paper since):

=============  =====================================================  ==============================
sweep          second view                                            steps (:data:`SWEEP_STEPS`)
=============  =====================================================  ==============================
rotation       in-plane rotation about the image centre               0, 15, ..., 90 degrees
scale          zoom about the image centre (> 1: closer)              0.5 .. 2, ``2 ** (k / 3)``
illumination   ``clip(gain * I) ** gamma``, ``gain = 2 ** (-t / 2)``,   t = 0, 0.5, ..., 3
               ``gamma = 2 ** (t / 2)`` (darker, contrast bent)
viewpoint      the photo's plane turned about its vertical axis, seen  0, 10, ..., 60 degrees
               by a 60-degree camera (:func:`~sand_jax.data.homography.tilt_homography`)
=============  =====================================================  ==============================

The first view is the photo's centre window of ``crop_hw`` pixels at the photo's own resolution
(shrunk only when the photo is smaller). The second view is the photo itself seen through the
step's homography ``H`` (so it shows real photo content beyond the first view's borders and is
black only where it sees outside the photo), warped with the anti-aliasing of
:class:`~sand_jax.data.homography.HomographyPairs`. Ground truth: points of the first view
(the same draw at every step) with ``c2 = H c1``, kept where every bilinear tap of the second
view around ``c2`` sees the photo. Every sweep holds the identity step (rotation 0, scale 1,
illumination 0, viewpoint 0), where both views are the same array values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sand_jax.data.homography import _warp_antialiased, tilt_homography
from sand_jax.data.record import PairRecord, as_rgb_float
from sand_jax.geometry import apply_homography, in_image_mask

__all__ = ["SWEEPS", "SWEEP_STEPS", "SWEEP_UNITS", "SweepStep", "photometric_change",
           "sweep_homography", "sweep_pairs"]

SWEEPS = ("rotation", "scale", "illumination", "viewpoint")
SWEEP_STEPS: dict[str, tuple[float, ...]] = {
    "rotation": tuple(float(d) for d in range(0, 91, 15)),
    "scale": tuple(2.0 ** (k / 3) for k in range(-3, 4)),
    "illumination": tuple(k / 2 for k in range(0, 7)),
    "viewpoint": tuple(float(d) for d in range(0, 61, 10)),
}
SWEEP_UNITS = {"rotation": "degrees", "scale": "zoom factor", "illumination": "t (gain 2^-t/2, gamma 2^t/2)",
               "viewpoint": "degrees of tilt"}
VIEWPOINT_AXIS_DEG = 90.0  # the plane turns about the image's vertical axis (a sideways move)


class SweepStep(NamedTuple):
    """One step of a sweep.

    Attributes:
      value: the step's strength (degrees, zoom factor or ``t``).
      homography: ``(3, 3)`` float64, first view -> second view.
      records: one :class:`~sand_jax.data.record.PairRecord` per photo; ``image1`` of a photo is
        one read-only array shared by every step.
    """

    value: float
    homography: np.ndarray
    records: list[PairRecord]


def _about_centre(m: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    h, w = image_hw
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    to = np.array([[1.0, 0.0, cx], [0.0, 1.0, cy], [0.0, 0.0, 1.0]])
    back = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    return to @ m @ back


def sweep_homography(kind: str, value: float, image_hw: tuple[int, int]) -> np.ndarray:
    """The ``(3, 3)`` homography of one step (module docstring) on ``image_hw`` pixel
    coordinates: ``T(c) R(value) T(-c)`` (rotation, degrees, clockwise on screen as y points
    down), ``T(c) diag(value, value, 1) T(-c)`` (scale), the identity (illumination), or
    :func:`~sand_jax.data.homography.tilt_homography` by ``value`` degrees about the vertical
    axis (viewpoint)."""
    if kind not in SWEEPS:
        raise ValueError(f"sweep_homography: kind must be one of {SWEEPS}, got {kind!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"sweep_homography: value must be finite, got {value}")
    if kind == "rotation":
        t = math.radians(value)
        m = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
        return _about_centre(m, image_hw)
    if kind == "scale":
        if not value > 0:
            raise ValueError(f"sweep_homography: a scale must be > 0, got {value}")
        return _about_centre(np.diag([value, value, 1.0]), image_hw)
    if kind == "illumination" or value == 0:
        return np.eye(3)  # (tilt_homography's K I K^-1 is the identity only up to rounding)
    return tilt_homography(image_hw, value, VIEWPOINT_AXIS_DEG)


def photometric_change(image: np.ndarray, t: float) -> np.ndarray:
    """``clip(gain * image, 0, 1) ** gamma`` with ``gain = 2 ** (-t / 2)`` and ``gamma = 2 ** (t / 2)``
    on ``(H, W, 3)`` float32 in [0, 1] (``t = 0``: the image unchanged); float32."""
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"photometric_change: t must be finite and >= 0, got {t}")
    image = np.asarray(image, np.float32)
    if t == 0:
        return image
    gain, gamma = np.float32(2.0 ** (-t / 2)), np.float32(2.0 ** (t / 2))
    return (np.clip(image * gain, 0.0, 1.0) ** gamma).astype(np.float32)


def _window(photo_hw: tuple[int, int], crop_hw: tuple[int, int]) -> np.ndarray:
    """First-view-from-photo transform: the centre window at the photo's resolution."""
    ph, pw = photo_hw
    ch, cw = crop_hw
    z = min(1.0, (pw - 1) / (cw - 1), (ph - 1) / (ch - 1))  # photo pixels per view pixel
    ox, oy = (pw - 1 - z * (cw - 1)) / 2.0, (ph - 1 - z * (ch - 1)) / 2.0
    return np.array([[1 / z, 0.0, -ox / z], [0.0, 1 / z, -oy / z], [0.0, 0.0, 1.0]])


def sweep_pairs(
    kind: str,
    photos: Sequence[np.ndarray],
    *,
    crop_hw: tuple[int, int] = (240, 320),
    n_points: int = 2000,
    seed: int = 0,
    steps: Sequence[float] | None = None,
) -> list[SweepStep]:
    """The pairs of one sweep, for every step and photo (module docstring).

    Args:
      kind: one of :data:`SWEEPS`.
      photos: ``(H, W[, 3])`` images (uint8 or float in [0, 1]), at least ``2 x 2``.
      crop_hw: ``(H, W)`` of both views, each >= 2.
      n_points: candidate ground-truth points drawn per photo (from
        ``np.random.default_rng([seed, photo index])``, the same at every step and in every
        sweep); those the second view does not see are dropped, the rest are the record's.
      seed: seed of the points.
      steps: the steps' values (default :data:`SWEEP_STEPS` of ``kind``).

    Returns:
      One :class:`SweepStep` per step.
    """
    if kind not in SWEEPS:
        raise ValueError(f"sweep_pairs: kind must be one of {SWEEPS}, got {kind!r}")
    if len(crop_hw) != 2 or min(crop_hw) < 2:
        raise ValueError(f"sweep_pairs: crop_hw must be (H, W) with sizes >= 2, got {crop_hw}")
    if n_points < 1 or not photos:
        raise ValueError(f"sweep_pairs: needs n_points >= 1 and at least one photo, got {n_points} and {len(photos)}")
    crop_hw = (int(crop_hw[0]), int(crop_hw[1]))
    ch, cw = crop_hw
    prepared = []
    for i, photo in enumerate(photos):
        photo = as_rgb_float(photo, f"photos[{i}]")
        if min(photo.shape[:2]) < 2:
            raise ValueError(f"sweep_pairs: photos[{i}] of shape {photo.shape} is too small")
        a1 = _window(photo.shape[:2], crop_hw)
        image1 = _warp_antialiased(photo, a1, crop_hw)
        image1.setflags(write=False)  # shared by every step's record
        c1 = np.random.default_rng([seed, i]).uniform([0.0, 0.0], [cw - 1, ch - 1], size=(n_points, 2))
        prepared.append((photo, a1, image1, c1))
    out = []
    for value in (SWEEP_STEPS[kind] if steps is None else steps):
        h = sweep_homography(kind, value, crop_hw)
        records = []
        for photo, a1, image1, c1 in prepared:
            m2 = h @ a1
            if kind == "illumination":
                image2 = photometric_change(_warp_antialiased(photo, m2, crop_hw), float(value))
            else:
                image2 = _warp_antialiased(photo, m2, crop_hw)
            c2 = apply_homography(h, c1)
            keep = in_image_mask(c2, crop_hw)
            # Every bilinear tap around c2 must see the photo, not the black outside.
            inv2 = np.linalg.inv(m2)
            for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
                tap = np.floor(np.nan_to_num(c2, nan=-1e9)) + [dx, dy]
                keep &= in_image_mask(apply_homography(inv2, tap), photo.shape[:2])
            matches = np.concatenate([c1[keep], c2[keep]], axis=1).astype(np.float32)
            records.append(PairRecord(image1, image2.astype(np.float32), matches,
                                      np.ones(matches.shape[0], bool), int(matches.shape[0])))
        out.append(SweepStep(float(value), h, records))
    return out
