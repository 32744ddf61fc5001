"""Training-source registry for the trainer's ``--data`` flag.

``build_source(name, **options)`` builds one of:

- ``photos`` (default): :class:`~sand_jax.data.homography.HomographyPairs` on ``TRAIN_PHOTOS``.
  Options: ``photos`` (names, default ``TRAIN_PHOTOS``), ``crop_hw``, ``n_positives``,
  ``source_scale_range``, ``scale_range``, ``max_rotation_deg``, ``perspective``,
  ``max_translation``, ``brightness``, ``contrast``, ``noise_std``, ``blur_sigma_max``,
  ``strength``, ``viewpoint_deg``, ``illumination``, ``min_positives``, ``max_tries``.
  ``photos`` (for ``scenes`` too) may name folders of the user's own photos
  (:func:`sand_jax.data.photos.resolve_photos`); a held-out image among them is refused.
- ``kitti``: :class:`~sand_jax.data.kitti.KittiOdometry`. Options: ``root`` (required),
  ``sequences``, ``camera``, ``frame_gap``, ``n_positives``, ``crop_hw``, ``min_positives``,
  ``occlusion_radius``, ``depth_tolerance``, ``min_depth``, ``max_tries``.
- ``disparity``: :class:`~sand_jax.data.dense_maps.DisparityPairs`. Options: ``root``
  (required), ``left_dir``, ``right_dir``, ``disparity_dir``, ``n_positives``, ``crop_hw``,
  ``scale``, ``occlusion_radius``, ``depth_tolerance``, ``min_positives``, ``max_tries``.
- ``flow``: :class:`~sand_jax.data.dense_maps.FlowPairs`. Options: ``root`` (required),
  ``image1_dir``, ``image2_dir``, ``flow_dir``, ``image2_rename``, ``n_positives``,
  ``crop_hw``, ``scale``, ``min_positives``, ``max_tries``.
- ``depth``: :class:`~sand_jax.data.depth_pose.DepthPoseSource`. Options: ``root``
  (required), ``frame_gap``, ``depth_scale``, ``n_positives``, ``crop_hw``, ``pixel_stride``,
  ``occlusion_radius``, ``depth_tolerance``, ``min_depth``, ``check_target_depth``,
  ``min_positives``, ``max_tries``.
- ``scenes``: :class:`~sand_jax.data.scenes.RenderedScenes`, rendered 3D scenes (nothing
  read from disk but the photo folders named in ``photos``). Options: ``crop_hw``, ``n_positives``, ``cameras``, ``camera_weights``,
  ``max_orbit_deg``, ``fov_deg``, ``n_objects``, ``photos``, ``photo_fraction``, ``strength``,
  ``supersample``, ``min_positives``, ``max_tries``.

Each option means what the class documents. Options may also be given as strings (from a
command line), converted by the option's declared type: ``none`` -> None; ``true``/``false``;
numbers; tuples separated by ``+`` (``sequences=00+01``, ``image2_rename=_10+_11``) or, for
numeric tuples, also ``x`` (``crop_hw=160x320``). :func:`parse_source_spec` splits a whole
``name:key=value,key=value`` flag.

Batches need one image size: give ``crop_hw`` for sources whose images vary in size (KITTI
sequences differ; ``photos`` always crops).

The Middlebury pair (``skimage.data.stereo_motorcycle``) and the held-out photos are
evaluation data: this registry refuses to make a training source from them.
"""

from __future__ import annotations

import collections.abc
import inspect
import os
import types
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from sand_jax.data.dense_maps import DisparityPairs, FlowPairs
from sand_jax.data.depth_pose import DepthPoseSource
from sand_jax.data.homography import HomographyPairs
from sand_jax.data.kitti import KittiOdometry
from sand_jax.data.photos import EVALUATION_ONLY, HELDOUT_PHOTOS, TRAIN_PHOTOS, is_photo_folder, load_photo, resolve_photos
from sand_jax.data.record import PairSource, as_rgb_float
from sand_jax.data.scenes import RenderedScenes

__all__ = ["GENERATED", "SOURCES", "build_source", "parse_source_spec"]

SOURCES: dict[str, Callable[..., PairSource]] = {
    "photos": HomographyPairs,
    "kitti": KittiOdometry,
    "disparity": DisparityPairs,
    "flow": FlowPairs,
    "depth": DepthPoseSource,
    "scenes": RenderedScenes,
}
# Sources that read nothing from disk (no ``root`` option).
GENERATED = ("photos", "scenes")
_EVALUATION_NAMES = ("middlebury", "stereo_motorcycle", "motorcycle")


def parse_source_spec(spec: str) -> tuple[str, dict[str, str]]:
    """``'kitti:root=/data/kitti,crop_hw=160x320'`` -> ``('kitti', {'root': ..., ...})``."""
    name, _, rest = spec.partition(":")
    options: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"data option {item!r} in {spec!r} is not key=value")
        options[key.strip()] = value.strip()
    return name.strip(), options


def _coerce(key: str, value: str, tp: Any) -> Any:
    """``value`` (command-line text) as the option's declared type ``tp`` (a type hint)."""
    if value.lower() == "none":
        return None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(key, value, option)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0])
    if tp is bool:
        if value.lower() in ("true", "1", "yes"):
            return True
        if value.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"option {key}={value!r}: expected true or false")
    try:
        if origin in (tuple, collections.abc.Sequence):
            kind = args[0] if args else str
            if kind is str:
                return tuple(value.split("+"))
            return tuple(kind(v) for v in value.replace("x", "+").split("+"))
        if tp in (int, float):
            return tp(value)
    except ValueError:
        name = tp.__name__ if isinstance(tp, type) else str(tp)  # tuple[float, float], not tuple
        raise ValueError(f"option {key}={value!r} does not parse as {name}") from None
    return value


def _refuse_evaluation_photos(photos: Any) -> None:
    import skimage.data  # Only when arrays are passed: the comparison needs the originals.

    held = [load_photo(n) for n in HELDOUT_PHOTOS]
    left, right, _ = skimage.data.stereo_motorcycle()
    held += [as_rgb_float(left), as_rgb_float(right)]
    for i, photo in enumerate(photos):
        if isinstance(photo, str):
            continue
        photo = as_rgb_float(photo, f"photos[{i}]")
        if any(h.shape == photo.shape and np.allclose(h, photo, atol=1 / 255) for h in held):
            raise ValueError(f"photos[{i}] is held-out evaluation data; it cannot be trained on")


def build_source(name: str = "photos", **options: Any) -> PairSource:
    """Builds the training source ``name`` with ``options`` (see the module docstring)."""
    key = name.strip().lower()
    if key in _EVALUATION_NAMES:
        raise ValueError(
            f"{name!r} (Middlebury stereo_motorcycle) is evaluation-only data; train on "
            f"one of {sorted(SOURCES)}"
        )
    if key not in SOURCES:
        raise ValueError(f"unknown data source {name!r}; choose from {sorted(SOURCES)}")
    cls = SOURCES[key]
    params = dict(inspect.signature(cls.__init__).parameters)
    params.pop("self")
    unknown = sorted(set(options) - set(params))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for data source {key!r}; valid: {sorted(params)}")
    hints = typing.get_type_hints(cls.__init__)
    kwargs = {
        k: _coerce(k, v, hints.get(k, str)) if isinstance(v, str) and k != "root" else v
        for k, v in options.items()
    }
    if key in GENERATED:
        photos = kwargs.pop("photos", TRAIN_PHOTOS)
        if any(isinstance(p, str) and is_photo_folder(p) for p in photos):
            photos = resolve_photos([p for p in photos if isinstance(p, str)])[1] + [
                p for p in photos if not isinstance(p, str)]
        banned = [p for p in photos if isinstance(p, str) and p in EVALUATION_ONLY]
        if banned:
            raise ValueError(f"photos {banned} are held-out evaluation data; train on {TRAIN_PHOTOS}")
        if any(not isinstance(p, str) for p in photos):
            _refuse_evaluation_photos(photos)
        if key == "photos":
            return HomographyPairs(photos, **kwargs)
        return RenderedScenes(photos=photos, **kwargs)
    if "root" not in kwargs:
        raise ValueError(f"data source {key!r} needs root=<folder>")
    kwargs["root"] = os.fspath(kwargs["root"])
    return cls(**kwargs)
