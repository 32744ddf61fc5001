"""Rendered rectified stereo pairs with exact disparity and per-pixel class labels.

Built on the rendered scenes of :mod:`sand_jax.data.scenes` (layouts, textures, the pinhole
:class:`~sand_jax.data.scenes.Camera` and its renderer) and the analytic ray caster of
:mod:`sand_jax.data.raycast`. For record ``index``, from ``np.random.default_rng([seed, index])``:

1. **A scene** and the left camera: :func:`~sand_jax.data.scenes.random_scene` (indoor or
   outdoor, 6-20 objects), the horizontal field of view uniform in ``fov_deg``.
2. **The right camera**: the ``stereo`` mode of the scenes source — the same intrinsics and
   orientation, the centre moved by the baseline ``b`` along the left camera's x axis (a
   rectified pair). The baseline is drawn so that the disparities fill the search range: with
   ``z_near`` the 2nd percentile of the left view's depths, ``b = u * max_disparity * z_near /
   f`` with ``u`` uniform in ``disparity_fill`` (KITTI's 192 levels play this role for its
   fixed rig), then halved until the segment between the two centres is free of surfaces.
3. **Ground truth**, exact per pixel centre: the left depth ``z`` along the optical axis (the
   first surface by ray casting) and the disparity ``d = f b / z``, so that left pixel
   ``(x, y)`` sees the point right pixel ``(x - d, y)`` sees (``x_right = x_left - d``, the
   KITTI / Middlebury sign). ``nonocc`` marks pixels whose point is also the first surface of
   the right camera's ray and lands inside the right image.
4. **Class labels** of both views from the primitive each pixel's ray hits (:data:`CLASSES`):
   the outdoor ground plane and the indoor floor are ``ground``; the outdoor enclosure (the
   layout's far background, 40-80 m away, whose walls fill the view above the horizon where a
   street scene shows sky; its top face is rarely in view) is ``sky``; the indoor room's walls
   and ceiling are ``wall``; the street's building blocks are ``building``; objects are
   ``box``, ``sphere``, ``cylinder``, and thin rectangles ``strip`` (wires, rails: aspect ratio
   8 or more) or ``panel`` (signs, boards). Pixels whose ray hits nothing get
   :data:`IGNORE_LABEL`.
5. **Images**: both views under the same light and one auto-exposure gain (a synchronised rig
   exposes both at one instant), then a per-view gain and sensor noise scaled by ``strength``.

How primitives map to roles follows how :func:`~sand_jax.data.scenes.random_scene` builds
layouts (it exposes no roles): primitive 0 is the outdoor ground (a ``rect``) or the indoor
room (a ``box``); outdoors, primitive 1 is the enclosure; building blocks are the only other
boxes whose rotation keeps the world's vertical exactly (``_rot_y``; object boxes are tilted
by a random draw). :func:`primitive_classes` is where that reading lives.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sand_jax.data import raycast
from sand_jax.data.photos import EVALUATION_ONLY, TRAIN_PHOTOS, load_photo
from sand_jax.data.record import DataError, as_rgb_float
from sand_jax.data.scenes import Camera, Scene, pixel_rays, random_scene, render

__all__ = ["CLASSES", "IGNORE_LABEL", "RenderedStereo", "StereoRecord", "label_map", "primitive_classes", "stereo_truth"]

CLASSES: tuple[str, ...] = ("sky", "ground", "wall", "building", "box", "sphere", "cylinder", "strip", "panel")
IGNORE_LABEL = 255
_CLASS = {name: i for i, name in enumerate(CLASSES)}
_STRIP_ASPECT = 8.0  # scenes.py: strips are >= 16 times longer than wide, panels <= 4


class StereoRecord(NamedTuple):
    """One rectified pair and its ground truth.

    Attributes:
      left, right: ``(H, W, 3)`` float32 images in [0, 1].
      disparity: ``(H, W)`` float32 left disparity in px (``inf`` where no surface).
      nonocc: ``(H, W)`` bool, the left pixel's point is seen by the right camera, inside the image.
      labels: ``(H, W)`` uint8 class ids of the left view (:data:`CLASSES`, ``IGNORE_LABEL``).
      labels_right: the same for the right view.
      focal: ``f`` in px.
      baseline: ``b`` in metres.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    nonocc: np.ndarray
    labels: np.ndarray
    labels_right: np.ndarray
    focal: float
    baseline: float


def primitive_classes(scene: Scene) -> np.ndarray:
    """``(P,)`` int class id per primitive of a :func:`~sand_jax.data.scenes.random_scene`
    layout (module docstring). The indoor room gets ``wall``; :func:`label_map` labels its
    floor ``ground``."""
    prims = scene.primitives
    outdoor = prims[0].kind == "rect"
    out = np.empty(len(prims), np.int64)
    for i, p in enumerate(prims):
        if i == 0:
            out[i] = _CLASS["ground"] if outdoor else _CLASS["wall"]
        elif outdoor and i == 1:
            out[i] = _CLASS["sky"]
        elif p.kind == "box":
            upright = np.array_equal(np.asarray(p.rotation)[1], [0.0, 1.0, 0.0])
            out[i] = _CLASS["building"] if outdoor and upright else _CLASS["box"]
        elif p.kind == "rect":
            a, b = p.size[:2]
            out[i] = _CLASS["strip"] if max(a, b) >= _STRIP_ASPECT * min(a, b) else _CLASS["panel"]
        else:
            out[i] = _CLASS[p.kind]
    return out


def label_map(scene: Scene, camera: Camera, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Class ids ``(H, W)`` uint8 and depth ``(H, W)`` float64 (along the optical axis; ``inf``
    where no surface) at the pixel centres of ``camera``."""
    h, w = hw
    rays = pixel_rays(camera, np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2))
    hits = raycast.cast(scene.primitives, camera.centre, rays)
    classes = primitive_classes(scene)
    labels = np.where(hits.index >= 0, classes[np.maximum(hits.index, 0)], IGNORE_LABEL)
    # The indoor room's floor (its face of local y = +b; world y points down) is ground.
    sel = np.nonzero(hits.index == 0)[0] if scene.primitives[0].kind == "box" else np.zeros(0, np.int64)
    if len(sel):
        room = scene.primitives[0]
        points = camera.centre + hits.t[sel, None] * rays[sel]
        local = (points - room.centre) @ np.asarray(room.rotation).T / np.asarray(room.size)
        floor = (np.argmax(np.abs(local), axis=1) == 1) & (local[:, 1] > 0)
        labels[sel[floor]] = _CLASS["ground"]
    return labels.reshape(h, w).astype(np.uint8), hits.t.reshape(h, w)


def stereo_truth(
    scene: Scene, left: Camera, right: Camera, hw: tuple[int, int], depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Disparity ``f b / z`` ``(H, W)`` of the rectified pair ``(left, right)`` from the left
    ``depth (H, W)``, and the ``nonocc`` mask (the point is the right camera's first surface
    and projects inside the right image)."""
    h, w = hw
    baseline = float(np.linalg.norm(right.centre - left.centre))
    with np.errstate(divide="ignore"):
        disparity = left.k[0, 0] * baseline / depth
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2).astype(np.float64)
    finite = np.isfinite(depth.ravel())
    nonocc = np.zeros(h * w, bool)
    points = left.centre + depth.ravel()[finite, None] * pixel_rays(left, grid[finite])
    seen = raycast.first_hit_distance(scene.primitives, right.centre, points) >= 1.0 - 1e-7
    x_right = grid[finite, 0] - disparity.ravel()[finite]
    nonocc[np.nonzero(finite)[0]] = seen & (x_right >= 0) & (x_right <= w - 1)
    return disparity.astype(np.float32), nonocc.reshape(h, w)


def _free(scene: Scene, start: np.ndarray, end: np.ndarray, clearance: float = 0.2) -> bool:
    """Whether the segment ``start -> end`` (and ``clearance`` beyond) meets no surface."""
    length = float(np.linalg.norm(end - start))
    direction = (end - start) / length
    t = raycast.cast(scene.primitives, start[None], direction[None]).t[0]
    return bool(t > length + clearance)


def _light(rng: np.random.Generator) -> np.ndarray:
    elevation = math.radians(rng.uniform(15, 80))  # from above (world -y), to a side
    azimuth = rng.uniform(-math.pi, math.pi)
    return np.array([math.cos(elevation) * math.sin(azimuth), -math.sin(elevation),
                     math.cos(elevation) * math.cos(azimuth)])


def _expose(rng: np.random.Generator, image: np.ndarray, gain: float, strength: float) -> np.ndarray:
    """The rig's exposure ``gain``, a per-view gain of up to +-2^(0.3 strength) and Gaussian
    noise of std up to 0.02 strength; every draw is made whatever ``strength`` is, so the random
    stream does not depend on it."""
    jitter = 2.0 ** (rng.uniform(-0.3, 0.3) * strength)
    noise = rng.standard_normal(image.shape).astype(np.float32) * np.float32(rng.uniform(0, 0.02) * strength)
    return np.clip(image * np.float32(gain * jitter) + noise, 0.0, 1.0).astype(np.float32)


class RenderedStereo:
    """Rendered rectified stereo pairs with exact disparity and class labels (module docstring).

    Args:
      image_hw: ``(H, W)`` of both views (rendered at that size).
      max_disparity: the search range the baseline is drawn for (px).
      disparity_fill: ``(lo, hi)``: the near (2nd-percentile) disparity is this fraction of
        ``max_disparity``.
      fov_deg: range of the horizontal field of view (uniform).
      n_objects: range of the number of objects per scene.
      photos: training photo names (or images) textures may be cut from; held-out photos are
        refused.
      photo_fraction: share of surfaces textured with photo crops.
      strength: scales the per-view photometric change (0: none).
      supersample: rays per pixel along each axis for the images (ground truth is at pixel
        centres).
      max_tries: scenes whose cameras cannot be placed are redrawn up to this many times.

    ``get(seed, index)`` returns a :class:`StereoRecord`; every index is a new scene.
    """

    def __init__(
        self,
        *,
        image_hw: tuple[int, int] = (64, 128),
        max_disparity: int = 32,
        disparity_fill: tuple[float, float] = (0.5, 0.95),
        fov_deg: tuple[float, float] = (45.0, 90.0),
        n_objects: tuple[int, int] = (6, 20),
        photos: Sequence[str] | Sequence[np.ndarray] = TRAIN_PHOTOS,
        photo_fraction: float = 0.25,
        strength: float = 0.5,
        supersample: int = 1,
        max_tries: int = 8,
    ) -> None:
        if len(image_hw) != 2 or min(image_hw) < 8:
            raise ValueError(f"image_hw must be (H, W) with sizes >= 8; got {tuple(image_hw)}")
        if not 1 <= max_disparity < image_hw[1]:
            raise ValueError(f"max_disparity must be in [1, W = {image_hw[1]}); got {max_disparity}")
        if len(disparity_fill) != 2 or not 0 < disparity_fill[0] <= disparity_fill[1] <= 1:
            raise ValueError(f"disparity_fill must be (lo, hi) with 0 < lo <= hi <= 1; got {tuple(disparity_fill)}")
        if len(fov_deg) != 2 or not 10 <= fov_deg[0] <= fov_deg[1] < 170:
            raise ValueError(f"fov_deg must be (lo, hi) with 10 <= lo <= hi < 170; got {tuple(fov_deg)}")
        if len(n_objects) != 2 or not 0 <= n_objects[0] <= n_objects[1]:
            raise ValueError(f"n_objects must be (lo, hi) with 0 <= lo <= hi; got {tuple(n_objects)}")
        if not 0 <= photo_fraction <= 1:
            raise ValueError(f"photo_fraction must be in [0, 1]; got {photo_fraction}")
        if not (strength >= 0 and math.isfinite(strength)):
            raise ValueError(f"strength must be finite and >= 0; got {strength}")
        if not 1 <= int(supersample) <= 4 or max_tries < 1:
            raise ValueError(f"need supersample in 1..4 and max_tries >= 1; got {supersample}, {max_tries}")
        banned = [p for p in photos if isinstance(p, str) and p in EVALUATION_ONLY]
        if banned:
            raise ValueError(f"photos {banned} are held-out evaluation data; texture with {TRAIN_PHOTOS}")
        self._photos = tuple(load_photo(p) if isinstance(p, str) else as_rgb_float(p, f"photos[{i}]")
                             for i, p in enumerate(photos))
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.max_disparity = int(max_disparity)
        self.disparity_fill = (float(disparity_fill[0]), float(disparity_fill[1]))
        self.fov_deg = (float(fov_deg[0]), float(fov_deg[1]))
        self.n_objects = (int(n_objects[0]), int(n_objects[1]))
        self.photo_fraction = float(photo_fraction)
        self.strength = float(strength)
        self.supersample = int(supersample)
        self.max_tries = int(max_tries)

    def __len__(self) -> int:
        return 2**31 - 1

    def cameras(self, rng: np.random.Generator) -> tuple[Scene, Camera, Camera, np.ndarray, np.ndarray]:
        """A scene, the rectified pair and the left view's labels and depth (for tests)."""
        h, w = self.image_hw
        for _ in range(self.max_tries):
            fov = math.radians(rng.uniform(*self.fov_deg))
            f = (w / 2.0) / math.tan(fov / 2.0)
            left, scene = random_scene(rng, self.image_hw, f, photos=self._photos,
                                       n_objects=self.n_objects, photo_fraction=self.photo_fraction)
            labels, depth = label_map(scene, left, self.image_hw)
            finite = depth[np.isfinite(depth)]
            if finite.size < 0.99 * h * w:
                continue  # the camera is outside the closed layout
            z_near = float(np.percentile(finite, 2))
            baseline = rng.uniform(*self.disparity_fill) * self.max_disparity * z_near / f
            for _ in range(6):
                centre = left.centre + baseline * left.rotation[0]
                if _free(scene, left.centre, centre):
                    return scene, left, Camera(left.k, left.rotation, centre), labels, depth
                baseline /= 2
        raise DataError(f"no stereo camera pair could be placed in {self.max_tries} scenes")

    def get(self, seed: int, index: int) -> StereoRecord:
        """The pair for ``(seed, index)``."""
        if index < 0:
            raise ValueError(f"index must be >= 0; got {index}")
        rng = np.random.default_rng([seed, index])
        scene, left, right, labels, depth = self.cameras(rng)
        disparity, nonocc = stereo_truth(scene, left, right, self.image_hw, depth)
        labels_right, _ = label_map(scene, right, self.image_hw)
        light, ambient = _light(rng), rng.uniform(0.35, 0.7)
        image_l = render(scene, left, self.image_hw, light, ambient, self.supersample)
        image_r = render(scene, right, self.image_hw, light, ambient, self.supersample)
        # One auto-exposure for the rig (from the left view, bounded): a synchronised pair.
        gain = float(np.clip(0.45 / max(float(image_l.mean()), 1e-6), 0.7, 3.0))
        image_l = _expose(rng, image_l, gain, self.strength)
        image_r = _expose(rng, image_r, gain, self.strength)
        baseline = float(np.linalg.norm(right.centre - left.centre))
        return StereoRecord(image_l, image_r, disparity, nonocc, labels, labels_right,
                            float(left.k[0, 0]), baseline)
