"""Sources from dense ground truth: stereo disparity maps and optical flow maps.

Folder layout: one folder per modality under ``root``, files paired by name (the stem, the
file name without extension). Images may be ``.png``, ``.jpg``, ``.jpeg``, ``.ppm``, ``.bmp``
or ``.tif(f)``. The defaults are the KITTI 2012 / 2015 ``training`` folders::

    root/                     (e.g. data_scene_flow/training)
      image_2/000000_10.png   left image at t    (disparity: first image; flow: first image)
      image_3/000000_10.png   right image at t   (disparity: second image)
      image_2/000000_11.png   left image at t+1  (flow: second image)
      disp_noc_0/000000_10.png  disparity of the left image (KITTI uint16 PNG, or .pfm)
      flow_noc/000000_10.png    flow from t to t+1 (KITTI uint16 PNG, or .flo)

For your own data, e.g. ``left/ right/ disparity/`` (``*.pfm`` with ``inf`` for unknown, or
KITTI PNGs) or ``image1/ image2/ flow/`` (``*.flo`` or KITTI flow PNGs), pass the folder names;
for flow the second image has the flow file's stem, changed by ``image2_rename`` if given
(KITTI: ``('_10', '_11')``).

Correspondences: disparity ``c2 = (x - d, y)``, flow ``c2 = c1 + (u, v)``, sampled at valid
pixel centres of the first image whose match lies inside the second; invalid values (0 in
KITTI PNGs, ``inf``/NaN in PFM, unknown in ``.flo``) are dropped. The ``*_noc`` ("not
occluded") KITTI folders are the defaults because a match to a point hidden in the second
image teaches a descriptor nothing true; disparity maps are additionally passed through the
z-buffer occlusion test of :func:`sand_jax.geometry.disparity_correspondences`. Flow has no
depth, so flow maps that label occluded pixels (KITTI ``flow_occ``) keep them.
"""

from __future__ import annotations

import os

import numpy as np

from sand_jax.data import formats
from sand_jax.data.record import DataError, PairRecord, make_record, random_crop, rescale_pair
from sand_jax.geometry import disparity_correspondences, flow_correspondences

__all__ = ["DisparityPairs", "FlowPairs", "read_disparity"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _index(folder: str, exts: tuple[str, ...]) -> dict[str, str]:
    """``{stem: path}`` of the files in ``folder`` with one of ``exts``."""
    if not os.path.isdir(folder):
        raise DataError(f"missing folder: {folder}")
    out = {}
    for name in sorted(os.listdir(folder)):
        stem, ext = os.path.splitext(name)
        if ext.lower() in exts:
            out.setdefault(stem, os.path.join(folder, name))
    return out


class _DenseMaps:
    """Shared pairing, cropping and record building for the dense-map sources."""

    _map_exts: tuple[str, ...] = ()

    def __init__(
        self,
        root: str | os.PathLike,
        dirs: tuple[str, str, str],
        rename: tuple[str, str] | None,
        *,
        n_positives: int,
        crop_hw: tuple[int, int] | None,
        scale: float,
        min_positives: int,
        max_tries: int,
    ) -> None:
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise DataError(f"missing data root folder: {root}")
        if n_positives < 1 or min_positives < 0 or max_tries < 1 or not scale > 0:
            raise ValueError("need n_positives >= 1, min_positives >= 0, max_tries >= 1, scale > 0")
        if crop_hw is not None and (len(crop_hw) != 2 or min(crop_hw) < 1):
            raise ValueError(f"crop_hw must be None or (H, W); got {crop_hw}")
        self.n_positives, self.min_positives, self.max_tries = n_positives, min_positives, max_tries
        self.crop_hw = None if crop_hw is None else (int(crop_hw[0]), int(crop_hw[1]))
        self.scale = float(scale)
        first_dir, second_dir, map_dir = (os.path.join(root, d) for d in dirs)
        maps = _index(map_dir, self._map_exts)
        if not maps:
            raise DataError(f"no {'/'.join(self._map_exts)} files in {map_dir}")
        firsts, seconds = _index(first_dir, IMAGE_EXTS), _index(second_dir, IMAGE_EXTS)
        self._pairs: list[tuple[str, str, str]] = []
        for stem, map_path in maps.items():
            stem2 = stem.replace(*rename) if rename else stem
            if stem not in firsts:
                raise DataError(f"{map_path} has no image {os.path.join(first_dir, stem)}.*")
            if stem2 not in seconds:
                raise DataError(f"{map_path} has no image {os.path.join(second_dir, stem2)}.*")
            self._pairs.append((firsts[stem], seconds[stem2], map_path))

    def __len__(self) -> int:
        return len(self._pairs)

    def paths(self, index: int) -> tuple[str, str, str]:
        """``(image1, image2, map)`` paths of record ``index``."""
        return self._pairs[index % len(self._pairs)]

    def _matches(self, path: str, image_hw: tuple[int, int]) -> np.ndarray:
        raise NotImplementedError

    def get(self, seed: int, index: int) -> PairRecord:
        if index < 0:
            raise ValueError(f"index must be >= 0; got {index}")
        path1, path2, map_path = self.paths(index)
        image1, image2 = formats.read_image(path1), formats.read_image(path2)
        if image1.shape != image2.shape:
            raise DataError(f"{path1} {image1.shape} and {path2} {image2.shape} differ in size")
        matches = self._matches(map_path, image1.shape[:2])
        image1, image2, matches = rescale_pair(image1, image2, matches, self.scale)
        rng = np.random.default_rng([seed, index])
        if self.crop_hw is not None:
            image1, image2, matches = random_crop(
                rng, image1, image2, matches, self.crop_hw, min_positives=self.min_positives,
                max_tries=self.max_tries, name=f"{path1} (after scaling)",
            )
        return make_record(rng, image1, image2, matches, self.n_positives)


def read_disparity(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A disparity map: ``(disparity (H, W) float32, valid (H, W) bool)``. A KITTI uint16 PNG
    (stored 0 is invalid; disparity 0 there) or a one-channel PFM (values as stored; non-finite
    or non-positive ones invalid). Raises :class:`DataError` (one line naming the file) for an
    unreadable, truncated, 8-bit or multi-channel map."""
    path = os.fspath(path)
    if path.lower().endswith(".png"):
        disparity, valid = formats.read_kitti_disparity(path)
        return np.where(valid, disparity, 0.0).astype(np.float32), valid
    disparity = formats.read_pfm(path)
    if disparity.ndim != 2:
        raise DataError(f"{path}: a disparity PFM must have one channel; got {disparity.shape}")
    with np.errstate(invalid="ignore"):
        return disparity, np.isfinite(disparity) & (disparity > 0)


def _check_map_shape(path: str, shape: tuple[int, ...], image_hw: tuple[int, int]) -> None:
    if tuple(shape[:2]) != tuple(image_hw):
        raise DataError(f"{path}: map of size {shape[:2]} for images of size {image_hw}")


class DisparityPairs(_DenseMaps):
    """Rectified stereo pairs with the first image's disparity (implements ``PairSource``).

    Args:
      root: data root (layout in the module docstring).
      left_dir, right_dir, disparity_dir: folder names under ``root``.
      n_positives: matches per record.
      crop_hw: random crop (same window in both images) after scaling; None keeps full size.
      scale: resize factor for images and matches (pixel-centre convention).
      occlusion_radius, depth_tolerance: z-buffer test of
        :func:`~sand_jax.geometry.disparity_correspondences`; ``occlusion_radius=None`` off.
      min_positives, max_tries: a crop with fewer matches is redrawn up to ``max_tries`` times.

    ``len()`` is the number of disparity files; index ``i`` reads pair ``i % len``.
    """

    _map_exts = (".png", ".pfm")

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        left_dir: str = "image_2",
        right_dir: str = "image_3",
        disparity_dir: str = "disp_noc_0",
        n_positives: int = 2048,
        crop_hw: tuple[int, int] | None = None,
        scale: float = 1.0,
        occlusion_radius: int | None = 1,
        depth_tolerance: float = 0.03,
        min_positives: int = 64,
        max_tries: int = 8,
    ) -> None:
        super().__init__(
            root, (left_dir, right_dir, disparity_dir), None, n_positives=n_positives,
            crop_hw=crop_hw, scale=scale, min_positives=min_positives, max_tries=max_tries,
        )
        self.occlusion_radius, self.depth_tolerance = occlusion_radius, depth_tolerance

    def _matches(self, path: str, image_hw: tuple[int, int]) -> np.ndarray:
        disparity, _ = read_disparity(path)
        _check_map_shape(path, disparity.shape, image_hw)
        return disparity_correspondences(
            disparity, occlusion_radius=self.occlusion_radius, depth_tolerance=self.depth_tolerance
        )


class FlowPairs(_DenseMaps):
    """Image pairs with forward optical flow of the first image (implements ``PairSource``).

    Args:
      root: data root (layout in the module docstring).
      image1_dir, image2_dir, flow_dir: folder names under ``root``.
      image2_rename: ``(old, new)``: the second image's stem is the flow file's stem with
        ``old`` replaced by ``new`` (KITTI ``('_10', '_11')``); None: the same stem.
      n_positives, crop_hw, scale, min_positives, max_tries: as for :class:`DisparityPairs`.

    ``len()`` is the number of flow files; index ``i`` reads pair ``i % len``.
    """

    _map_exts = (".png", ".flo")

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        image1_dir: str = "image_2",
        image2_dir: str = "image_2",
        flow_dir: str = "flow_noc",
        image2_rename: tuple[str, str] | None = ("_10", "_11"),
        n_positives: int = 2048,
        crop_hw: tuple[int, int] | None = None,
        scale: float = 1.0,
        min_positives: int = 64,
        max_tries: int = 8,
    ) -> None:
        if image2_rename is not None and len(image2_rename) != 2:
            raise ValueError(f"image2_rename must be (old, new) or None; got {image2_rename}")
        super().__init__(
            root, (image1_dir, image2_dir, flow_dir), image2_rename, n_positives=n_positives,
            crop_hw=crop_hw, scale=scale, min_positives=min_positives, max_tries=max_tries,
        )

    def _matches(self, path: str, image_hw: tuple[int, int]) -> np.ndarray:
        read = formats.read_kitti_flow if path.lower().endswith(".png") else formats.read_flo
        flow, valid = read(path)
        _check_map_shape(path, flow.shape, image_hw)
        return flow_correspondences(flow, valid)
