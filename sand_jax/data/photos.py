"""The colour photos bundled with scikit-image, split once into training and held-out sets.

The split is fixed so that evaluation on held-out photos means the same thing in every run:

- ``TRAIN_PHOTOS``: astronaut, rocket (natural scenes), immunohistochemistry, retina,
  hubble_deep_field (microscopy / medical / astronomy textures) and colorwheel (smooth colour
  gradients, a hard case for a descriptor).
- ``HELDOUT_PHOTOS``: chelsea and coffee, two natural photos never trained on.

- ``GREY_PHOTOS``: the bundled greyscale photos (replicated to RGB): brick, grass, gravel
  (textures), camera, coins, moon, clock (scenes and objects), page and text (print). Not in
  the default training set; ``--photos`` can add them (``train.config``).

A folder of the user's own photos (the photo corpus's ``train`` split included,
:mod:`sand_jax.data.corpus`) stands wherever a photo name does (``--photos DIR``):
:func:`resolve_photos` loads every image file in it (sorted by name, not recursive), and the
training-source registry refuses any of them that is a held-out image.

Excluded on purpose: ``cat`` (the very same image as ``chelsea``, so it would leak the held-out
set), ``logo`` (a flat graphic), binary or synthetic images (horse, checkerboards), images that
need the optional ``pooch`` download, and ``stereo_motorcycle``, which is the project's held-out
Middlebury evaluation pair.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sand_jax.data.record import DataError, as_rgb_float

__all__ = [
    "GREY_PHOTOS", "HELDOUT_PHOTOS", "TRAIN_PHOTOS", "EVALUATION_ONLY", "PHOTO_GROUPS",
    "PHOTO_SUFFIXES", "expand_photo_groups", "is_photo_folder", "load_photo", "load_photo_folder",
    "resolve_photos",
]

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff", ".webp")

TRAIN_PHOTOS: tuple[str, ...] = (
    "astronaut",
    "rocket",
    "immunohistochemistry",
    "retina",
    "hubble_deep_field",
    "colorwheel",
)
GREY_PHOTOS: tuple[str, ...] = (
    "brick", "grass", "gravel", "camera", "coins", "moon", "clock", "page", "text",
)
HELDOUT_PHOTOS: tuple[str, ...] = ("chelsea", "coffee")
# Names that must never become training data (cat is chelsea under another name).
EVALUATION_ONLY: tuple[str, ...] = HELDOUT_PHOTOS + ("cat", "stereo_motorcycle")
# Names that stand for several photos on a command line (``--photos train,grey``).
PHOTO_GROUPS: dict[str, tuple[str, ...]] = {"train": TRAIN_PHOTOS, "grey": GREY_PHOTOS}


def expand_photo_groups(names: tuple[str, ...]) -> tuple[str, ...]:
    """``names`` with the groups of ``PHOTO_GROUPS`` expanded, in order, without repeats."""
    out: list[str] = []
    for name in names:
        for n in PHOTO_GROUPS.get(name, (name,)):
            if n not in out:
                out.append(n)
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _load(name: str) -> np.ndarray:
    import skimage.data  # Deferred: importing the library does no I/O.

    image = as_rgb_float(getattr(skimage.data, name)(), f"skimage.data.{name}")
    image.setflags(write=False)  # Shared by the cache: callers must not modify it.
    return image


def load_photo(name: str) -> np.ndarray:
    """Loads one of ``TRAIN_PHOTOS + GREY_PHOTOS + HELDOUT_PHOTOS`` as float32 ``(H, W, 3)``
    in [0, 1] (grey replicated to three channels).

    The array is cached and read-only; copy it before changing it.
    """
    known = TRAIN_PHOTOS + GREY_PHOTOS + HELDOUT_PHOTOS
    if name not in known:
        raise DataError(f"unknown photo {name!r}; choose from {known}")
    return _load(name)


def is_photo_folder(entry: str) -> bool:
    """Whether a ``--photos`` entry names a folder (it contains a path separator, or is an
    existing directory) rather than a bundled photo or group name."""
    return os.sep in entry or "/" in entry or os.path.isdir(entry)


@functools.lru_cache(maxsize=8)
def _load_folder(path: str) -> tuple[tuple[str, ...], tuple[np.ndarray, ...]]:
    from sand_jax.data.formats import read_image  # Deferred: cv2 is imported only to read files.

    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"photos: {path}: not a folder")
    files = sorted(f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise DataError(f"photos: {path}: a folder without images ({', '.join(PHOTO_SUFFIXES[:3])}, ...)")
    images = []
    for f in files:
        image = as_rgb_float(read_image(f), str(f))
        if not np.all(np.isfinite(image)):
            raise DataError(f"photos: {f}: non-finite pixel values")
        image.setflags(write=False)
        images.append(image)
    return tuple(f"{folder.name}/{f.name}" for f in files), tuple(images)


def load_photo_folder(path: str | os.PathLike) -> tuple[tuple[str, ...], tuple[np.ndarray, ...]]:
    """``(names, images)`` of every image file directly in folder ``path``, sorted by file
    name: names ``'<folder>/<file>'``, images float32 ``(H, W, 3)`` in [0, 1] (grey replicated),
    cached and read-only. A missing folder, one without images or an unreadable file is a
    one-line :class:`DataError` naming it."""
    return _load_folder(os.path.abspath(os.fspath(path)))


def resolve_photos(entries: Sequence[str]) -> tuple[list[str], list[str | np.ndarray]]:
    """``(names, photos)`` for ``--photos`` entries: groups expanded, bundled names kept as
    names (loaded by the sources), folders replaced by their images (:func:`load_photo_folder`)."""
    names: list[str] = []
    photos: list[str | np.ndarray] = []
    for entry in expand_photo_groups(tuple(entries)):
        if is_photo_folder(entry):
            folder_names, images = load_photo_folder(entry)
            names.extend(folder_names)
            photos.extend(images)
        else:
            names.append(entry)
            photos.append(entry)
    return names, photos
