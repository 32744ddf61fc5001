"""Self-supervised pairs from single photos: a random homography and photometric changes.

For record ``index`` the source takes photo ``index % len(photos)`` and, from
``np.random.default_rng([seed, index])``:

1. a crop window in the photo (``crop_hw`` output pixels, each covering
   ``source_scale_range`` photo pixels) that gives image1;
2. a homography ``H`` in image1 coordinates (scale, rotation, perspective, translation about
   the crop centre); image2 is the photo seen through ``H`` (image2 = photo warped by
   ``H @ A1``, so image2 shows real photo content beyond image1's borders and is black only
   where it sees outside the photo);
3. random points ``c1`` in image1 with ``c2 = H c1``, kept where ``c2`` is inside image2 and
   every bilinear tap of image2 around ``c2`` shows the photo (not the black border);
4. independent photometric changes on each image (blur, contrast, brightness, noise).

Two further changes are off by default and drawn from a stream of their own
(``np.random.default_rng([seed, index, EXTRA_STREAM])``), so enabling them leaves every other
draw of a record as it was:

- ``viewpoint_deg``: an out-of-plane tilt of the photo's plane, as a camera with a 60-degree
  field of view sees it after turning by up to this angle about a random axis in the plane
  (:func:`tilt_homography`), composed after ``H``;
- ``illumination``: gamma, per-channel gain and a smooth multiplicative shading field on each
  image, then JPEG compression of half the images (:func:`illumination_change`).

Both images are warped from the photo with anti-aliasing (a Gaussian pre-blur when a warp
shrinks the photo), so strong down-scaling does not alias.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from sand_jax.data.photos import load_photo
from sand_jax.data.record import DataError, PairRecord, as_rgb_float, make_record
from sand_jax.geometry import apply_homography, in_image_mask

__all__ = ["EXTRA_STREAM", "HomographyPairs", "illumination_change", "random_homography", "tilt_homography"]

EXTRA_STREAM = 0x7117  # the viewpoint and illumination draws (independent of the base draws)
TILT_FOV_DEG = 60.0  # the field of view of the camera that sees the tilted plane


def _translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def random_homography(
    rng: np.random.Generator,
    image_hw: tuple[int, int],
    *,
    scale_range: tuple[float, float],
    max_rotation_deg: float,
    perspective: float,
    max_translation: float,
) -> np.ndarray:
    """A random ``(3, 3)`` homography acting on ``image_hw`` pixel coordinates.

    ``H = T(c + t) R(theta) S(s) P T(-c)`` about the image centre ``c``: the scale ``s`` is
    log-uniform in ``scale_range``; ``theta`` uniform in ``+-max_rotation_deg``; ``P`` has
    bottom row ``(a / W, b / H, 1)`` with ``a, b`` uniform in ``+-perspective`` (so the local
    scale varies by up to ``perspective / 2`` between the centre and an edge); ``t`` is uniform
    in ``+-max_translation`` times the image size.
    """
    h, w = image_hw
    lo, hi = scale_range
    if not 0 < lo <= hi:
        raise ValueError(f"scale_range must satisfy 0 < lo <= hi; got {scale_range}")
    s = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    theta = math.radians(rng.uniform(-max_rotation_deg, max_rotation_deg))
    a, b = rng.uniform(-perspective, perspective, size=2)
    tx, ty = rng.uniform(-max_translation, max_translation, size=2) * np.array([w, h])
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    rot = np.array(
        [[math.cos(theta), -math.sin(theta), 0.0], [math.sin(theta), math.cos(theta), 0.0],
         [0.0, 0.0, 1.0]]
    )
    scale = np.diag([s, s, 1.0])
    persp = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [a / w, b / h, 1.0]])
    return _translation(cx + tx, cy + ty) @ rot @ scale @ persp @ _translation(-cx, -cy)


def tilt_homography(image_hw: tuple[int, int], tilt_deg: float, axis_deg: float,
                    *, fov_deg: float = TILT_FOV_DEG) -> np.ndarray:
    """The ``(3, 3)`` homography from a fronto-parallel view of a plane to the view after the
    plane turns by ``tilt_deg`` about an axis in the plane through the image centre, at
    ``axis_deg`` from the image x axis; the camera has a horizontal field of view ``fov_deg``.

    With the camera ``K`` (focal ``f = (W / 2) / tan(fov / 2)``, centre ``c``) and the plane
    ``Z = f`` (so pixel ``u`` sees ``X = f K^-1 u``), a plane point moves to
    ``X' = R (X - p) + p`` with ``p = (0, 0, f)``: ``H = K (R + (p - R p) n^T / f) K^-1``
    with ``n = (0, 0, 1)``. A tilt of 0 is the identity.
    """
    h, w = image_hw
    if not 0 <= tilt_deg < 90 or not 0 < fov_deg < 180:
        raise ValueError(f"need 0 <= tilt_deg < 90 and 0 < fov_deg < 180; got {tilt_deg}, {fov_deg}")
    f = (w / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    k = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    axis = np.array([math.cos(math.radians(axis_deg)), math.sin(math.radians(axis_deg)), 0.0])
    t = math.radians(tilt_deg)
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = math.cos(t) * np.eye(3) + math.sin(t) * cross + (1 - math.cos(t)) * np.outer(axis, axis)
    p = np.array([0.0, 0.0, f])
    n = np.array([0.0, 0.0, 1.0])
    m = rot + np.outer(p - rot @ p, n) / f
    hom = k @ m @ np.linalg.inv(k)
    return hom / hom[2, 2]


def _shading_field(rng: np.random.Generator, hw: tuple[int, int], grid: int = 3) -> np.ndarray:
    """A smooth ``(H, W)`` field in [-1, 1]: a ``grid x grid`` uniform draw, bicubically
    upsampled (clipped)."""
    coarse = rng.uniform(-1.0, 1.0, size=(grid, grid)).astype(np.float32)
    return np.clip(cv2.resize(coarse, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC), -1.0, 1.0)


def illumination_change(rng: np.random.Generator, image: np.ndarray, strength: float) -> np.ndarray:
    """``image`` (``(H, W, 3)`` float32 in [0, 1]) under another illumination and camera:
    ``clip(image * gain * 2 ** (0.5 s F)) ** gamma`` with ``gamma = 2 ** U(-0.5 s, 0.5 s)``,
    per-channel ``gain = 2 ** U(-0.3 s, 0.3 s)`` and ``F`` a smooth shading field
    (:func:`_shading_field`); then, for half the draws, JPEG at quality
    ``round(100 - (100 - q) min(s, 1))`` with ``q`` uniform in 40..95. ``s = strength``;
    every draw happens whatever ``s`` is. Returns float32 in [0, 1]."""
    s = float(strength)
    gamma = 2.0 ** rng.uniform(-0.5, 0.5)
    gain = 2.0 ** rng.uniform(-0.3, 0.3, size=3)
    field = _shading_field(rng, image.shape[:2])
    jpeg = rng.uniform() < 0.5
    quality = int(rng.integers(40, 96))
    if s <= 0:
        return image
    shade = np.exp2(np.float32(0.5 * s) * field)[..., None]
    out = image * (gain ** s).astype(np.float32) * shade
    out = np.clip(out, 0.0, 1.0) ** np.float32(gamma ** s)
    out = out.astype(np.float32)
    if jpeg:
        q = int(round(100 - (100 - quality) * min(s, 1.0)))
        ok, buf = cv2.imencode(".jpg", np.round(out * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])
        if not ok:  # cv2 refuses only impossible arrays; keep the uncompressed image then
            return out
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(255.0)
    return out


def _warp_antialiased(photo: np.ndarray, m: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``out(p) = photo(m^-1 p)`` by bilinear sampling, 0 outside the photo.

    Where the warp shrinks the photo by a factor f > 1 (measured at the output centre), the
    photo is first blurred with sigma (f - 1) / 2 (the rule skimage's rescale uses). Only the
    photo region the output can see is blurred, to keep large photos cheap.
    """
    oh, ow = out_hw
    ph, pw = photo.shape[:2]
    inv = np.linalg.inv(m)
    corners = np.array([[0, 0], [ow - 1, 0], [0, oh - 1], [ow - 1, oh - 1]], np.float64)
    centre = np.array([[(ow - 1) / 2, (oh - 1) / 2]])
    probe = apply_homography(inv, np.concatenate([centre, centre + [1, 0], centre + [0, 1]]))
    jac = np.stack([probe[1] - probe[0], probe[2] - probe[0]], axis=1)
    shrink = math.sqrt(abs(np.linalg.det(jac)))
    sigma = max(0.0, (shrink - 1.0) / 2.0)
    src = apply_homography(inv, corners)
    if not np.all(np.isfinite(src)):
        # The horizon crosses the output: fall back to the whole photo.
        x0, y0, x1, y1 = 0, 0, pw, ph
    else:
        pad = int(math.ceil(3 * sigma)) + 2
        x0 = max(0, int(math.floor(src[:, 0].min())) - pad)
        y0 = max(0, int(math.floor(src[:, 1].min())) - pad)
        x1 = min(pw, int(math.ceil(src[:, 0].max())) + pad + 1)
        y1 = min(ph, int(math.ceil(src[:, 1].max())) + pad + 1)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((oh, ow, 3), np.float32)
    region = photo[y0:y1, x0:x1]
    if sigma > 0.1:
        region = cv2.GaussianBlur(region, (0, 0), sigma)
    m_region = m @ _translation(x0, y0)
    return cv2.warpPerspective(
        np.ascontiguousarray(region), m_region, (ow, oh), flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )


def _photometric(
    rng: np.random.Generator,
    image: np.ndarray,
    *,
    brightness: float,
    contrast: float,
    noise_std: float,
    blur_sigma_max: float,
) -> np.ndarray:
    # Draws happen unconditionally so the random stream does not depend on which are enabled.
    sigma = rng.uniform(0.0, blur_sigma_max)
    c = rng.uniform(1.0 - contrast, 1.0 + contrast)
    b = rng.uniform(-brightness, brightness)
    std = rng.uniform(0.0, noise_std)
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    if sigma > 0.1:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    mean = image.mean(axis=(0, 1), keepdims=True)
    image = (image - mean) * np.float32(c) + mean + np.float32(b) + noise * np.float32(std)
    return np.clip(image, 0.0, 1.0).astype(np.float32)


class HomographyPairs:
    """Homography-warped photo pairs: the default training source (implements ``PairSource``).

    Args:
      photos: photo names (see :mod:`sand_jax.data.photos`) or images (``(H, W)`` or
        ``(H, W, 3)``, uint8 or float in [0, 1]).
      crop_hw: output size of both images.
      n_positives: matches per record (capped/padded, see ``pad_matches``).
      source_scale_range: photo pixels per image1 pixel, log-uniform (clipped so the window fits
        the photo); sets how much of a photo one crop shows.
      scale_range: relative scale of image2 to image1 (log-uniform).
      max_rotation_deg: rotation of image2, uniform in +-this.
      perspective: perspective strength (see :func:`random_homography`).
      max_translation: shift of image2, as a fraction of the crop size.
      brightness: additive brightness change, uniform in +-this (per image).
      contrast: contrast factor, uniform in ``1 +- contrast`` (per image).
      noise_std: Gaussian noise std, uniform in ``[0, noise_std]`` (per image).
      blur_sigma_max: Gaussian blur sigma, uniform in ``[0, blur_sigma_max]`` (per image).
      viewpoint_deg: out-of-plane tilt of image2's view, uniform in ``[0, viewpoint_deg]``
        about a random in-plane axis (:func:`tilt_homography`); 0 (default) draws nothing.
      illumination: strength of :func:`illumination_change` on each image; 0 (default)
        draws nothing.
      strength: one knob over all the above differences between the two images: geometric
        and photometric ranges (the tilt and illumination included) are multiplied by it (the
        scale range in log space). 0 gives identical images (up to the crop); 1 the
        configured ranges.
      min_positives: if a draw leaves fewer valid matches, a new homography is drawn, up to
        ``max_tries`` times (deterministically); the last draw is returned otherwise.
      max_tries: see ``min_positives``.

    ``len()`` is the number of photos; any non-negative index is valid and gives a new random
    pair of photo ``index % len``.
    """

    def __init__(
        self,
        photos: Sequence[str] | Sequence[np.ndarray],
        *,
        crop_hw: tuple[int, int] = (160, 160),
        n_positives: int = 1024,
        source_scale_range: tuple[float, float] = (0.5, 2.0),
        scale_range: tuple[float, float] = (0.75, 1.33),
        max_rotation_deg: float = 20.0,
        perspective: float = 0.2,
        max_translation: float = 0.15,
        brightness: float = 0.1,
        contrast: float = 0.2,
        noise_std: float = 0.02,
        blur_sigma_max: float = 1.0,
        viewpoint_deg: float = 0.0,
        illumination: float = 0.0,
        strength: float = 1.0,
        min_positives: int = 64,
        max_tries: int = 8,
    ) -> None:
        if isinstance(photos, (str, np.ndarray)) or len(photos) == 0:
            raise ValueError("photos must be a non-empty sequence of names or images")
        self._photos = [
            load_photo(p) if isinstance(p, str) else as_rgb_float(p, f"photos[{i}]")
            for i, p in enumerate(photos)
        ]
        self.photo_names = [p if isinstance(p, str) else f"array{i}" for i, p in enumerate(photos)]
        if len(crop_hw) != 2 or min(crop_hw) < 2:
            raise ValueError(f"crop_hw must be (H, W) with sizes >= 2; got {crop_hw}")
        for i, photo in enumerate(self._photos):
            if min(photo.shape[:2]) < 2:
                raise DataError(f"{self.photo_names[i]}: photo of shape {photo.shape} is too small")
        if n_positives < 1 or min_positives < 0 or max_tries < 1:
            raise ValueError("need n_positives >= 1, min_positives >= 0 and max_tries >= 1")
        lo, hi = source_scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"source_scale_range must satisfy 0 < lo <= hi; got {source_scale_range}")
        lo, hi = scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must satisfy 0 < lo <= hi; got {scale_range}")
        for name, value in [
            ("max_rotation_deg", max_rotation_deg), ("perspective", perspective),
            ("max_translation", max_translation), ("brightness", brightness),
            ("contrast", contrast), ("noise_std", noise_std),
            ("blur_sigma_max", blur_sigma_max), ("strength", strength),
            ("viewpoint_deg", viewpoint_deg), ("illumination", illumination),
        ]:
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and >= 0; got {value}")
        if viewpoint_deg * strength > 75:
            raise ValueError(f"viewpoint_deg times strength must be at most 75 (a plane seen edge-on "
                             f"shows nothing); got {viewpoint_deg * strength:g}")
        self.crop_hw = (int(crop_hw[0]), int(crop_hw[1]))
        self.n_positives = int(n_positives)
        self.min_positives = int(min_positives)
        self.max_tries = int(max_tries)
        self.source_scale_range = (float(source_scale_range[0]), float(source_scale_range[1]))
        self.scale_range = (float(lo) ** strength, float(hi) ** strength)
        self.max_rotation_deg = float(max_rotation_deg) * strength
        self.perspective = float(perspective) * strength
        self.max_translation = float(max_translation) * strength
        self.viewpoint_deg = float(viewpoint_deg) * strength
        self.illumination = float(illumination) * strength
        self.photometric = dict(
            brightness=float(brightness) * strength,
            contrast=min(float(contrast) * strength, 1.0),
            noise_std=float(noise_std) * strength,
            blur_sigma_max=float(blur_sigma_max) * strength,
        )

    def __len__(self) -> int:
        return len(self._photos)

    def _window(self, rng: np.random.Generator, photo_hw: tuple[int, int]) -> np.ndarray:
        """Image1-from-photo transform ``A1``: a crop window of random size and position."""
        ch, cw = self.crop_hw
        ph, pw = photo_hw
        lo, hi = self.source_scale_range
        z = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        z = min(z, (pw - 1) / (cw - 1), (ph - 1) / (ch - 1))  # The window must fit the photo.
        ox = rng.uniform(0.0, pw - 1 - z * (cw - 1))
        oy = rng.uniform(0.0, ph - 1 - z * (ch - 1))
        return np.array([[1 / z, 0.0, -ox / z], [0.0, 1 / z, -oy / z], [0.0, 0.0, 1.0]])

    def _draw(self, rng: np.random.Generator, photo: np.ndarray, extra: np.random.Generator):
        ch, cw = self.crop_hw
        ph, pw = photo.shape[:2]
        a1 = self._window(rng, (ph, pw))
        h = random_homography(
            rng, self.crop_hw, scale_range=self.scale_range,
            max_rotation_deg=self.max_rotation_deg, perspective=self.perspective,
            max_translation=self.max_translation,
        )
        if self.viewpoint_deg > 0:
            tilt = extra.uniform(0.0, self.viewpoint_deg)
            h = tilt_homography(self.crop_hw, tilt, extra.uniform(0.0, 180.0)) @ h
        m2 = h @ a1
        image1 = _warp_antialiased(photo, a1, self.crop_hw)
        image2 = _warp_antialiased(photo, m2, self.crop_hw)
        # Oversampled so that about n_positives survive typical overlaps.
        n_candidates = 2 * self.n_positives + 64
        c1 = rng.uniform([0.0, 0.0], [cw - 1, ch - 1], size=(n_candidates, 2))
        c2 = apply_homography(h, c1)
        keep = in_image_mask(c2, self.crop_hw)
        # Every bilinear tap of image2 around c2 must see the photo, not the black border: a
        # tap pixel is photo content iff its source point lies within the photo's pixel
        # centres (bilinear sampling there reads no outside pixel).
        inv2 = np.linalg.inv(m2)
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            tap = np.floor(np.nan_to_num(c2, nan=-1e9)) + [dx, dy]
            keep &= in_image_mask(apply_homography(inv2, tap), (ph, pw))
        matches = np.concatenate([c1[keep], c2[keep]], axis=1)
        return image1, image2, matches

    def get(self, seed: int, index: int) -> PairRecord:
        """The record for ``(seed, index)``: images ``crop_hw``, ``n_positives`` matches."""
        if index < 0:
            raise ValueError(f"index must be >= 0; got {index}")
        rng = np.random.default_rng([seed, index])
        extra = np.random.default_rng([seed, index, EXTRA_STREAM])
        photo = self._photos[index % len(self._photos)]
        for _ in range(self.max_tries):
            image1, image2, matches = self._draw(rng, photo, extra)
            if matches.shape[0] >= self.min_positives:
                break
        if self.illumination > 0:
            image1 = illumination_change(extra, image1, self.illumination)
            image2 = illumination_change(extra, image2, self.illumination)
        image1 = _photometric(rng, image1, **self.photometric)
        image2 = _photometric(rng, image2, **self.photometric)
        return make_record(rng, image1, image2, matches, self.n_positives)
