"""Rectified stereo sets with ground-truth disparity, read for evaluation (``--source``).

EVALUATION DATA: these readers hand whole pairs and their dense ground truth to the scorers
(``eval.stereo``, ``eval.disparity``); they are no training source.

Two layouts, named by a spec ``KIND:DIR``:

``kitti:DIR`` (KITTI 2015 / 2012 stereo, e.g. ``data_scene_flow/training``)::

    DIR/image_2/000000_10.png    left images
    DIR/image_3/000000_10.png    right images
    DIR/disp_occ_0/000000_10.png disparity of every pixel with ground truth (uint16 PNG, d / 256,
    DIR/disp_noc_0/000000_10.png   0 = invalid); noc: the pixels not occluded in the right image

Every disparity file is a pair (its stem names the images). At least one of the two
disparity folders must exist; ``all`` is ``disp_occ_0`` where it exists (else ``disp_noc_0``)
and ``nonocc`` is ``disp_noc_0`` where it exists (else the same as ``all``).

``middlebury:DIR`` (Middlebury 2014 / MiddEval3): ``DIR`` is one scene folder holding
``im0.png``, ``im1.png`` and ``disp0.pfm`` (or ``disp0GT.pfm``; ``inf`` = unknown) with an
optional ``mask0nocc.png`` (255 = not occluded, 128 = occluded, 0 = unknown), or a folder of
such scene folders (every one of them). Without a mask, ``nonocc`` is the same as ``all``.

Ground truth is ``(H, W)`` float32 with NaN where unknown (non-finite or non-positive in a PFM,
0 in a KITTI PNG). Scaling (``scale < 1``) resizes the images with ``cv2.INTER_AREA`` to
``round(H s) x round(W s)``; the disparity is area-averaged where every contributing pixel is
known and multiplied by the width ratio (the convention of ``eval.stereo`` for the bundled
Middlebury pair), and ``nonocc`` holds where every contributing pixel is non-occluded.

Every reader raises :class:`~sand_jax.data.record.DataError` naming the file (missing image or
folder, left / right / ground-truth size mismatch, an unreadable PNG or PFM).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import cv2
import numpy as np

from sand_jax.data import formats
from sand_jax.data.record import DataError

__all__ = ["KINDS", "PairFiles", "StereoPair", "list_pairs", "parse_spec", "read_pair", "scale_ground_truth"]

KINDS = ("kitti", "middlebury")


class PairFiles(NamedTuple):
    """The files of one pair: ``nonocc`` is a KITTI noc PNG, a Middlebury mask or None."""

    name: str
    left: str
    right: str
    disparity: str
    nonocc: str | None
    kind: str


class StereoPair(NamedTuple):
    """One rectified pair with ground truth.

    Attributes:
      name: the pair's name (file stem or scene folder).
      left, right: ``(H, W, 3)`` float32 images in [0, 1].
      disparity: ``(H, W)`` float32 left disparity, NaN where unknown.
      nonocc: ``(H, W)`` bool, known and not occluded in the right image.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    nonocc: np.ndarray


def parse_spec(spec: str) -> tuple[str, str]:
    """``'kitti:DIR'`` / ``'middlebury:DIR'`` -> ``(kind, DIR)``."""
    kind, sep, path = str(spec).partition(":")
    if not sep or kind not in KINDS or not path:
        raise DataError(f"--source {spec!r}: expected kitti:DIR or middlebury:DIR")
    return kind, path


def _pngs(folder: str) -> dict[str, str]:
    return {os.path.splitext(n)[0]: os.path.join(folder, n)
            for n in sorted(os.listdir(folder)) if n.lower().endswith(".png")}


def _kitti(root: str) -> list[PairFiles]:
    occ, noc = os.path.join(root, "disp_occ_0"), os.path.join(root, "disp_noc_0")
    if not (os.path.isdir(occ) or os.path.isdir(noc)):
        raise DataError(f"{root}: no disp_occ_0/ or disp_noc_0/ folder (KITTI stereo layout)")
    main = occ if os.path.isdir(occ) else noc
    maps = _pngs(main)
    if not maps:
        raise DataError(f"{main}: no disparity PNGs")
    nocs = _pngs(noc) if os.path.isdir(noc) and main != noc else None
    pairs = []
    for stem, path in maps.items():
        left, right = (os.path.join(root, d, stem + ".png") for d in ("image_2", "image_3"))
        for image in (left, right):
            if not os.path.isfile(image):
                raise DataError(f"missing image {image} (for {path})")
        extra = None
        if nocs is not None:
            if stem not in nocs:
                raise DataError(f"missing file {os.path.join(noc, stem + '.png')} (for {path})")
            extra = nocs[stem]
        pairs.append(PairFiles(stem, left, right, path, extra, "kitti"))
    return pairs


def _middlebury_scene(folder: str) -> PairFiles:
    left, right = os.path.join(folder, "im0.png"), os.path.join(folder, "im1.png")
    for image in (left, right):
        if not os.path.isfile(image):
            raise DataError(f"missing image {image}")
    gt = next((os.path.join(folder, n) for n in ("disp0.pfm", "disp0GT.pfm") if os.path.isfile(os.path.join(folder, n))), None)
    if gt is None:
        raise DataError(f"missing file {os.path.join(folder, 'disp0.pfm')} (or disp0GT.pfm)")
    mask = os.path.join(folder, "mask0nocc.png")
    return PairFiles(os.path.basename(os.path.normpath(folder)), left, right, gt,
                     mask if os.path.isfile(mask) else None, "middlebury")


def _middlebury(root: str) -> list[PairFiles]:
    if os.path.exists(os.path.join(root, "im0.png")):
        return [_middlebury_scene(root)]
    scenes = [os.path.join(root, n) for n in sorted(os.listdir(root)) if os.path.isdir(os.path.join(root, n))]
    scenes = [s for s in scenes if os.path.exists(os.path.join(s, "im0.png")) or os.path.exists(os.path.join(s, "im1.png"))]
    if not scenes:
        raise DataError(f"{root}: neither a Middlebury scene (im0.png, im1.png, disp0.pfm) nor a folder of scenes")
    return [_middlebury_scene(s) for s in scenes]


def list_pairs(spec: str) -> list[PairFiles]:
    """The pairs of a ``KIND:DIR`` spec (module docstring), files checked to exist."""
    kind, root = parse_spec(spec)
    if not os.path.isdir(root):
        raise DataError(f"--source {spec}: {root} is not a folder")
    return _kitti(root) if kind == "kitti" else _middlebury(root)


def _area(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if x.shape == hw:
        return x.astype(np.float64)
    return cv2.resize(x.astype(np.float64), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def scale_ground_truth(disparity: np.ndarray, nonocc: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth ``(H, W)`` (NaN unknown) and ``nonocc`` at size ``hw`` (module docstring)."""
    disparity = np.asarray(disparity, np.float64)
    valid = np.isfinite(disparity)
    if disparity.shape == tuple(hw):
        return disparity.astype(np.float32), np.asarray(nonocc, bool) & valid
    cover = _area(valid.astype(np.float64), hw)
    total = _area(np.where(valid, disparity, 0.0), hw)
    ok = cover > 1 - 1e-6
    gt = np.where(ok, total / np.maximum(cover, 1e-12), np.nan) * (hw[1] / disparity.shape[1])
    small_nonocc = ok & (_area((np.asarray(nonocc, bool) & valid).astype(np.float64), hw) > 1 - 1e-6)
    return gt.astype(np.float32), small_nonocc


def read_pair(files: PairFiles, *, scale: float = 1.0) -> StereoPair:
    """Reads (and scales) one pair; :class:`DataError` for unreadable or inconsistent files."""
    if not 0 < scale <= 1:
        raise ValueError(f"read_pair: scale must be in (0, 1], got {scale}")
    left, right = formats.read_image(files.left), formats.read_image(files.right)
    if left.shape != right.shape:
        raise DataError(f"{files.left} {left.shape[:2]} and {files.right} {right.shape[:2]} differ in size")
    if files.kind == "kitti":
        disparity, valid = formats.read_kitti_disparity(files.disparity)
        gt = np.where(valid, disparity, np.nan)
        if files.nonocc is not None:
            noc, noc_valid = formats.read_kitti_disparity(files.nonocc)
            if noc.shape != gt.shape:
                raise DataError(f"{files.nonocc} {noc.shape} and {files.disparity} {gt.shape} differ in size")
            nonocc = noc_valid & valid
        else:
            nonocc = valid
    else:
        gt = formats.read_pfm(files.disparity)
        if gt.ndim != 2:
            raise DataError(f"{files.disparity}: a disparity PFM must have one channel, got shape {gt.shape}")
        with np.errstate(invalid="ignore"):
            gt = np.where(np.isfinite(gt) & (gt > 0), gt, np.nan)
        valid = np.isfinite(gt)
        if files.nonocc is not None:
            mask = formats._imread_raw(files.nonocc)
            if mask.ndim == 3:
                mask = mask[..., 0]
            if mask.shape != gt.shape:
                raise DataError(f"{files.nonocc} {mask.shape} and {files.disparity} {gt.shape} differ in size")
            nonocc = valid & (mask == 255)
        else:
            nonocc = valid
    if gt.shape != left.shape[:2]:
        raise DataError(f"{files.disparity}: ground truth of size {gt.shape} for images of size {left.shape[:2]}")
    h, w = left.shape[:2]
    hw = (max(1, round(h * scale)), max(1, round(w * scale)))
    if hw != (h, w):
        left = cv2.resize(left, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    gt, nonocc = scale_ground_truth(gt, nonocc, hw)
    return StereoPair(files.name, left.astype(np.float32), right.astype(np.float32), gt, nonocc)
