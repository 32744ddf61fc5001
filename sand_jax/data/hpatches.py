"""Homography-related image pairs read from disk: HPatches sequences and a user's pairs list.

EVALUATION DATA: these readers hand whole image pairs and their ground-truth homography to the
keypoint-matching scorers (``python -m eval.matching --source hpatches:DIR`` or ``pairs:FILE``);
they are no training source.

``hpatches:DIR`` (the published ``hpatches-sequences-release`` layout, Balntas et al., CVPR
2017)::

    DIR/i_<name>/1.ppm ... 6.ppm    illumination sequences (the same view, other lighting)
    DIR/v_<name>/1.ppm ... 6.ppm    viewpoint sequences (a planar scene from other viewpoints)
    DIR/<seq>/H_1_2 ... H_1_6       3x3 homographies, as text, mapping image 1 to image k

Every pair is ``1 -> k``. A sequence may hold fewer images (from 2: ``1`` and ``2``) and its
images may be ``.png`` or ``.jpg`` instead of ``.ppm``; images of one sequence may differ in
size. ``DIR`` may also be one sequence folder itself. Folders not starting with ``i_`` or ``v_``
are ignored. Homographies act on pixel coordinates with pixel centres at integers (the OpenCV
convention in which HPatches' were estimated and are used).

``pairs:FILE`` (a list of your own pairs), one pair per line, ``#`` comments and blank lines
skipped, fields split by white space (quote a path holding spaces, shell style)::

    image1 image2 h11 h12 h13 h21 h22 h23 h31 h32 h33
    image1 image2 Hfile

The nine numbers (row-major) or the 3x3 text file ``Hfile`` (the HPatches format) give the
homography mapping ``image1`` to ``image2``; every path is relative to the folder of ``FILE``
(or absolute).

Every reader raises :class:`~sand_jax.data.record.DataError` with one line naming the file at
fault: a missing folder, image or homography, a homography file that is not nine finite numbers
or is singular, two files for one image number, an image without its homography (or the
reverse), an unreadable image.
"""

from __future__ import annotations

import os
import re
import shlex
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sand_jax.data import formats
from sand_jax.data.record import DataError

__all__ = [
    "IMAGE_EXTENSIONS",
    "KINDS",
    "PairFiles",
    "HomographyPair",
    "list_hpatches",
    "parse_spec",
    "read_homography",
    "read_pair",
    "read_pairs_file",
]

KINDS = ("hpatches", "pairs")
IMAGE_EXTENSIONS = (".ppm", ".png", ".jpg", ".jpeg")
SEQUENCE_KINDS = {"i": "illumination", "v": "viewpoint"}
_IMAGE_NAME = re.compile(r"^([0-9]+)(\.[A-Za-z]+)$")
_H_NAME = re.compile(r"^H_1_([0-9]+)$")


class PairFiles(NamedTuple):
    """One pair's files and its ground truth.

    Attributes:
      name: ``<sequence>/1-<k>`` for HPatches, ``<line number>:<image2 stem>`` for a pairs list.
      group: ``'illumination'`` or ``'viewpoint'`` (HPatches ``i_`` / ``v_``), ``'pairs'`` for a
        pairs list.
      sequence: the HPatches sequence folder name (the pairs list: the list file's name); the
        pairs of one sequence share ``image1``.
      image1, image2: image paths.
      homography: ``(3, 3)`` float64 mapping image-1 pixels to image-2 pixels.
      source: the file the homography was read from (an ``H_1_k`` file, or ``FILE:line``).
    """

    name: str
    group: str
    sequence: str
    image1: str
    image2: str
    homography: np.ndarray
    source: str


class HomographyPair(NamedTuple):
    """One pair read from disk.

    Attributes:
      files: its :class:`PairFiles`.
      image1: ``(H1, W1, 3)`` float32 in [0, 1].
      image2: ``(H2, W2, 3)`` float32 in [0, 1] (the size may differ from image 1's).
      homography: ``(3, 3)`` float64, image 1 -> image 2.
    """

    files: PairFiles
    image1: np.ndarray
    image2: np.ndarray
    homography: np.ndarray


def parse_spec(spec: str) -> tuple[str, str]:
    """``'hpatches:DIR'``, ``'hpatches:root=DIR'``, ``'pairs:FILE'`` or ``'pairs:file=FILE'``
    -> ``(kind, path)``; :class:`DataError` for another kind, key or an empty path."""
    kind, sep, rest = str(spec).partition(":")
    kind = kind.strip()
    if not sep or kind not in KINDS:
        raise DataError(f"--source {spec!r}: expected hpatches:DIR or pairs:FILE")
    key = "root" if kind == "hpatches" else "file"
    # NAME:key=value (the grammar of the other sources) unless the text is a path that exists.
    if re.match(r"^\s*[A-Za-z_]\w*\s*=", rest) and not os.path.exists(rest):
        options = {}
        for item in filter(None, (s.strip() for s in rest.split(","))):
            k, eq, v = item.partition("=")
            if not eq or k.strip() != key:
                raise DataError(f"--source {spec!r}: unknown option {item!r} (the only option of {kind} is {key}=)")
            options[key] = v
        rest = options.get(key, "")
    path = rest.strip()
    if not path:
        raise DataError(f"--source {spec!r}: empty {'folder' if kind == 'hpatches' else 'file'}")
    return kind, path


def _as_homography(values: Sequence[str], where: str) -> np.ndarray:
    """Nine numbers (text) as a finite, invertible ``(3, 3)`` float64 matrix."""
    if len(values) != 9:
        raise DataError(f"{where}: a homography needs 9 numbers, got {len(values)}")
    try:
        h = np.array([float(v) for v in values], np.float64).reshape(3, 3)
    except ValueError:
        bad = next(v for v in values if not _is_float(v))
        raise DataError(f"{where}: {bad!r} is not a number (a homography is 9 numbers)") from None
    if not np.all(np.isfinite(h)):
        raise DataError(f"{where}: the homography holds a non-finite number")
    # Singular up to float precision, measured scale-free (a homography is defined up to scale).
    s = np.linalg.svd(h, compute_uv=False)
    if not s[-1] > 1e-12 * s[0]:
        raise DataError(f"{where}: the homography is singular (it maps the image to a line or a point)")
    return h


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_homography(path: str | os.PathLike) -> np.ndarray:
    """Reads a 3x3 homography text file (HPatches ``H_1_k``: three rows of three numbers,
    white-space separated) -> ``(3, 3)`` float64; :class:`DataError` naming the file otherwise."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"missing homography file {path}")
    try:
        with open(path, "rb") as f:
            data = f.read()
        text = data.decode("utf-8")
    except OSError as e:
        raise DataError(f"could not read homography {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file (a homography is 9 numbers as text)") from None
    rows = [line.split() for line in text.splitlines() if line.strip()]
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        shape = "x".join(str(len(r)) for r in rows) or "empty"
        raise DataError(f"{path}: a homography file holds 3 rows of 3 numbers, got rows of {shape}")
    return _as_homography([v for r in rows for v in r], path)


def _sequence_files(folder: str) -> list[PairFiles]:
    """The pairs ``1 -> k`` of one HPatches sequence folder."""
    name = os.path.basename(os.path.normpath(folder))
    group = SEQUENCE_KINDS[name[0]]
    images: dict[int, str] = {}
    homographies: dict[int, str] = {}
    for entry in sorted(os.listdir(folder)):
        path = os.path.join(folder, entry)
        m = _IMAGE_NAME.match(entry)
        if m and m.group(2).lower() in IMAGE_EXTENSIONS and os.path.isfile(path):
            k = int(m.group(1))
            if k in images:
                raise DataError(f"{folder}: two files for image {k}: {os.path.basename(images[k])} and {entry}")
            images[k] = path
            continue
        m = _H_NAME.match(entry)
        if m:
            homographies[int(m.group(1))] = path
    if 1 not in images:
        raise DataError(f"{folder}: no image 1 (1.ppm, 1.png or 1.jpg) in an HPatches sequence folder")
    for k in sorted(homographies):
        if k not in images:
            raise DataError(f"{homographies[k]}: homography without its image {k} (e.g. {k}.ppm) in {folder}")
    targets = sorted(k for k in images if k != 1)
    if not targets:
        raise DataError(f"{folder}: only image 1; a sequence needs at least images 1 and 2")
    pairs = []
    for k in targets:
        if k not in homographies:
            raise DataError(f"missing homography file {os.path.join(folder, f'H_1_{k}')} (for {images[k]})")
        h = read_homography(homographies[k])
        pairs.append(PairFiles(f"{name}/1-{k}", group, name, images[1], images[k], h, homographies[k]))
    return pairs


def _is_sequence(path: str) -> bool:
    name = os.path.basename(os.path.normpath(path))
    return len(name) > 2 and name[:2] in ("i_", "v_") and os.path.isdir(path)


def list_hpatches(root: str | os.PathLike) -> list[PairFiles]:
    """Every pair ``1 -> k`` of the HPatches sequences under ``root`` (or of the one sequence
    ``root`` is), in sequence-name order; every homography is read and checked, every image
    checked to exist (module docstring). :class:`DataError` for a malformed layout."""
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise DataError(f"HPatches folder {root}: not a folder")
    if _is_sequence(root):
        return _sequence_files(root)
    sequences = [os.path.join(root, n) for n in sorted(os.listdir(root)) if _is_sequence(os.path.join(root, n))]
    if not sequences:
        raise DataError(f"{root}: no i_*/ or v_*/ sequence folders (the HPatches sequences layout)")
    return [p for s in sequences for p in _sequence_files(s)]


def read_pairs_file(path: str | os.PathLike) -> list[PairFiles]:
    """The pairs of a pairs list (module docstring), paths resolved against its folder, every
    homography read and checked, every image checked to exist."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"pairs list {path}: missing file")
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except OSError as e:
        raise DataError(f"could not read pairs list {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise DataError(f"pairs list {path}: not a text file") from None
    base = os.path.dirname(os.path.abspath(path))
    sequence = os.path.basename(path)
    pairs = []
    for number, line in enumerate(text.splitlines(), 1):
        where = f"{path}:{number}"
        try:
            fields = shlex.split(line, comments=True)
        except ValueError as e:
            raise DataError(f"{where}: {e}") from None
        if not fields:
            continue
        if len(fields) not in (3, 11):
            raise DataError(f"{where}: expected 'image1 image2 Hfile' or 'image1 image2' and 9 numbers, "
                            f"got {len(fields)} fields")
        image1, image2 = (os.path.join(base, f) for f in fields[:2])
        for image in (image1, image2):
            if not os.path.isfile(image):
                raise DataError(f"{where}: missing image {image}")
        if len(fields) == 3:
            h_path = os.path.join(base, fields[2])
            h, source = read_homography(h_path), h_path
        else:
            h, source = _as_homography(fields[2:], where), where
        stem = os.path.splitext(os.path.basename(image2))[0]
        pairs.append(PairFiles(f"{number}:{stem}", "pairs", sequence, image1, image2, h, source))
    if not pairs:
        raise DataError(f"pairs list {path}: no pairs (one line per pair: image1 image2 and a homography)")
    return pairs


def list_pairs(spec: str) -> list[PairFiles]:
    """The pairs of a ``hpatches:DIR`` or ``pairs:FILE`` spec (:func:`parse_spec`)."""
    kind, path = parse_spec(spec)
    return list_hpatches(path) if kind == "hpatches" else read_pairs_file(path)


def read_pair(files: PairFiles) -> HomographyPair:
    """Reads one pair's images (:func:`sand_jax.data.formats.read_image`; :class:`DataError`
    naming an unreadable file)."""
    return HomographyPair(files, formats.read_image(files.image1), formats.read_image(files.image2),
                          np.array(files.homography, np.float64))
