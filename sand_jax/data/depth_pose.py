"""A general depth + pose source: RGB-D sequences, rendered depth, multi-view reconstructions.

Folder layout::

    root/
      rgb/NAME.png          colour (or grey) images; sorted file names give the frame order
                            (.png .jpg .jpeg .ppm .bmp .tif .tiff)
      depth/NAME.png        z-depth of the same frame (distance along the optical axis, not
                            along the ray): 16-bit PNG holding depth * depth_scale (0 = unknown;
                            TUM RGB-D uses 5000, ScanNet 1000), or NAME.npy / NAME.pfm in
                            metres (non-finite or <= 0 = unknown)
      intrinsics.txt        one line per frame, or a single line shared by all frames:
                            9 numbers (K row-major) or 4 numbers (fx fy cx cy)
      poses.txt             one line per frame: camera-to-world, 16 numbers (4x4 row-major)
                            or 12 (the top 3x4)

Intrinsics and poses are always read from these files (never assumed); ``depth_scale`` must be
given for PNG depth. ``#`` starts a comment line in the text files. Pixel centres are at
integer coordinates, with K in that convention (OpenCV's).

Correspondences for frames (i, j), ``j - i`` in ``frame_gap``: the valid depth pixels of i
(every ``pixel_stride``-th) are back-projected with ``K_i``, moved to camera j with
``pose_j^-1 pose_i`` and projected with ``K_j``; kept when in front of camera j, inside image
j and visible there by the z-buffer test against all the projected points
(:func:`sand_jax.geometry.zbuffer_visible`), and consistent with frame j's own depth map
(:func:`sand_jax.geometry.depth_map_visible`: nothing nearer at or beside the point, which
catches occluders the first view could not see, and no farther surface where it should be).
"""

from __future__ import annotations

import os

import numpy as np

from sand_jax.data import formats
from sand_jax.data.dense_maps import IMAGE_EXTS
from sand_jax.data.record import DataError, PairRecord, make_record, random_crop
from sand_jax.geometry import (
    backproject_depth,
    depth_map_visible,
    in_image_mask,
    invert_rigid,
    positive_depth_mask,
    project_points,
    projection_matrix,
    transform_points,
    zbuffer_visible,
)

__all__ = ["DepthPoseSource", "depth_pose_correspondences", "read_intrinsics", "read_poses"]

DEPTH_EXTS = (".png", ".npy", ".pfm")


def _text_rows(path: str) -> list[tuple[int, np.ndarray]]:
    if not os.path.isfile(path):
        raise DataError(f"missing file: {path}")
    rows = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.split("#", 1)[0].replace(",", " ").strip()
            if not line:
                continue
            try:
                values = np.array([float(v) for v in line.split()], np.float64)
            except ValueError:
                raise DataError(f"{path}:{lineno}: non-numeric entry in {line!r}") from None
            if not np.all(np.isfinite(values)):
                raise DataError(f"{path}:{lineno}: non-finite number")
            rows.append((lineno, values))
    if not rows:
        raise DataError(f"{path}: no data lines")
    return rows


def read_intrinsics(path: str | os.PathLike, n_frames: int) -> np.ndarray:
    """Reads ``intrinsics.txt`` as ``(n_frames, 3, 3)`` (a single line is shared by all)."""
    path = os.fspath(path)
    rows = _text_rows(path)
    if len(rows) not in (1, n_frames):
        raise DataError(f"{path} has {len(rows)} lines; expected 1 or {n_frames} (one per frame)")
    ks = []
    for lineno, v in rows:
        if v.size == 4:
            k = np.array([[v[0], 0.0, v[2]], [0.0, v[1], v[3]], [0.0, 0.0, 1.0]])
        elif v.size == 9:
            k = v.reshape(3, 3)
        else:
            raise DataError(f"{path}:{lineno}: expected 9 numbers (K) or 4 (fx fy cx cy), found {v.size}")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], [0, 0, 1])):
            raise DataError(f"{path}:{lineno}: not an intrinsics matrix {k.tolist()}")
        ks.append(k)
    return np.stack(ks * n_frames if len(ks) == 1 else ks)


def read_poses(path: str | os.PathLike, n_frames: int) -> np.ndarray:
    """Reads ``poses.txt`` as ``(n_frames, 4, 4)`` camera-to-world rigid transforms."""
    path = os.fspath(path)
    rows = _text_rows(path)
    if len(rows) != n_frames:
        raise DataError(f"{path} has {len(rows)} poses for {n_frames} frames")
    poses = []
    for lineno, v in rows:
        if v.size not in (12, 16):
            raise DataError(f"{path}:{lineno}: expected 16 numbers (4x4) or 12 (3x4), found {v.size}")
        m = np.eye(4)
        m[: v.size // 4] = v.reshape(-1, 4)
        if not formats.is_rigid(m):
            raise DataError(f"{path}:{lineno}: not a rigid camera-to-world transform")
        poses.append(m)
    return np.stack(poses)


def depth_pose_correspondences(
    depth_i: np.ndarray,
    k_i: np.ndarray,
    pose_i: np.ndarray,
    k_j: np.ndarray,
    pose_j: np.ndarray,
    image_hw_j: tuple[int, int],
    *,
    depth_j: np.ndarray | None = None,
    pixel_stride: int = 1,
    occlusion_radius: int | None = 1,
    depth_tolerance: float = 0.03,
    min_depth: float = 1e-3,
) -> np.ndarray:
    """Matches from frame i's depth map into frame j.

    Args:
      depth_i: ``(H, W)`` z-depth of frame i (invalid: non-finite or <= 0).
      k_i, k_j: ``(3, 3)`` intrinsics; pose_i, pose_j: ``(4, 4)`` camera-to-world.
      image_hw_j: size of image j.
      depth_j: optional z-depth of frame j for the depth-agreement test.
      pixel_stride: use every ``pixel_stride``-th pixel in x and y.
      occlusion_radius: z-buffer radius (None: off); use about ``pixel_stride``.
      depth_tolerance: relative tolerance of both occlusion tests.
      min_depth: minimum depth in camera j.

    Returns:
      ``(M, 4)`` float64 rows ``(x_i, y_i, x_j, y_j)``.
    """
    depth_i = np.asarray(depth_i, np.float64)
    if depth_i.ndim != 2:
        raise ValueError(f"depth_i must be (H, W); got {depth_i.shape}")
    h, w = depth_i.shape
    ys, xs = np.mgrid[0:h:pixel_stride, 0:w:pixel_stride]
    pix, cam_i = backproject_depth(depth_i, k_i, np.stack([xs.ravel(), ys.ravel()], axis=1))
    cam_j = transform_points(invert_rigid(pose_j) @ np.asarray(pose_i, np.float64), cam_i)
    uv, z = project_points(projection_matrix(k_j), cam_j)
    keep = positive_depth_mask(z, min_depth=min_depth) & in_image_mask(uv, image_hw_j)
    if occlusion_radius is not None:
        front = positive_depth_mask(z, min_depth=min_depth)
        visible = np.zeros_like(keep)
        visible[front] = zbuffer_visible(
            uv[front], z[front], image_hw_j, radius=occlusion_radius, depth_tolerance=depth_tolerance
        )
        keep &= visible
    if depth_j is not None:
        depth_j = np.asarray(depth_j, np.float64)
        if depth_j.shape != tuple(image_hw_j):
            raise ValueError(f"depth_j must have shape {tuple(image_hw_j)}; got {depth_j.shape}")
        keep[keep] = depth_map_visible(
            uv[keep], z[keep], depth_j, radius=1 if occlusion_radius is None else occlusion_radius,
            depth_tolerance=depth_tolerance,
        )
    return np.concatenate([pix[keep], uv[keep]], axis=1)


class DepthPoseSource:
    """Frame pairs of a depth + pose sequence (implements ``PairSource``).

    Args:
      root: data root (layout in the module docstring).
      frame_gap: inclusive ``(lo, hi)`` range of ``j - i``.
      depth_scale: PNG depth units per metre (required for PNG depth).
      n_positives: matches per record.
      crop_hw: random crop (same window in both images); None keeps full size.
      pixel_stride, occlusion_radius, depth_tolerance, min_depth: see
        :func:`depth_pose_correspondences`.
      check_target_depth: also test agreement with frame j's depth map.
      min_positives, max_tries: a crop with fewer matches is redrawn up to ``max_tries`` times.

    ``len()`` is the number of pairs; index ``i`` reads pair ``i % len`` and draws the crop and
    subset from ``np.random.default_rng([seed, i])``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        frame_gap: tuple[int, int] = (1, 3),
        depth_scale: float | None = None,
        n_positives: int = 2048,
        crop_hw: tuple[int, int] | None = None,
        pixel_stride: int = 1,
        occlusion_radius: int | None = 1,
        depth_tolerance: float = 0.03,
        min_depth: float = 1e-3,
        check_target_depth: bool = True,
        min_positives: int = 64,
        max_tries: int = 8,
    ) -> None:
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise DataError(f"missing data root folder: {root}")
        lo, hi = frame_gap
        if not 1 <= lo <= hi:
            raise ValueError(f"frame_gap must satisfy 1 <= lo <= hi; got {frame_gap}")
        if n_positives < 1 or min_positives < 0 or max_tries < 1 or pixel_stride < 1:
            raise ValueError("need n_positives, max_tries, pixel_stride >= 1 and min_positives >= 0")
        if crop_hw is not None and (len(crop_hw) != 2 or min(crop_hw) < 1):
            raise ValueError(f"crop_hw must be None or (H, W); got {crop_hw}")
        rgb_dir, depth_dir = os.path.join(root, "rgb"), os.path.join(root, "depth")
        for d in (rgb_dir, depth_dir):
            if not os.path.isdir(d):
                raise DataError(f"missing folder: {d}")
        images = sorted(n for n in os.listdir(rgb_dir) if os.path.splitext(n)[1].lower() in IMAGE_EXTS)
        if not images:
            raise DataError(f"no images in {rgb_dir}")
        depths = {}
        for n in sorted(os.listdir(depth_dir)):
            stem, ext = os.path.splitext(n)
            if ext.lower() in DEPTH_EXTS:
                depths.setdefault(stem, os.path.join(depth_dir, n))
        self._images, self._depths = [], []
        for n in images:
            stem = os.path.splitext(n)[0]
            if stem not in depths:
                raise DataError(f"{os.path.join(rgb_dir, n)} has no depth {os.path.join(depth_dir, stem)}.*")
            if depths[stem].lower().endswith(".png") and not (depth_scale and depth_scale > 0):
                raise DataError(f"{depths[stem]}: PNG depth needs depth_scale (units per metre)")
            self._images.append(os.path.join(rgb_dir, n))
            self._depths.append(depths[stem])
        n_frames = len(images)
        self.intrinsics = read_intrinsics(os.path.join(root, "intrinsics.txt"), n_frames)
        self.poses = read_poses(os.path.join(root, "poses.txt"), n_frames)
        self._pairs = [(i, i + g) for i in range(n_frames) for g in range(lo, hi + 1) if i + g < n_frames]
        if not self._pairs:
            raise DataError(f"{root}: {n_frames} frames give no pairs with gaps {frame_gap}")
        self.root = root
        self.depth_scale = depth_scale
        self.n_positives, self.min_positives, self.max_tries = n_positives, min_positives, max_tries
        self.crop_hw = None if crop_hw is None else (int(crop_hw[0]), int(crop_hw[1]))
        self.check_target_depth = check_target_depth
        self.geometry = dict(
            pixel_stride=pixel_stride, occlusion_radius=occlusion_radius,
            depth_tolerance=depth_tolerance, min_depth=min_depth,
        )

    def __len__(self) -> int:
        return len(self._pairs)

    def pair(self, index: int) -> tuple[int, int]:
        """Frame indices ``(i, j)`` of record ``index``."""
        return self._pairs[index % len(self._pairs)]

    def _depth(self, f: int, hw: tuple[int, int]) -> np.ndarray:
        depth = formats.read_depth(self._depths[f], depth_scale=self.depth_scale)
        if depth.shape != hw:
            raise DataError(f"{self._depths[f]}: depth of size {depth.shape} for an image of {hw}")
        return depth

    def get(self, seed: int, index: int) -> PairRecord:
        if index < 0:
            raise ValueError(f"index must be >= 0; got {index}")
        i, j = self.pair(index)
        image1, image2 = formats.read_image(self._images[i]), formats.read_image(self._images[j])
        if image1.shape != image2.shape:
            raise DataError(f"{self._images[i]} and {self._images[j]} differ in size")
        hw = image1.shape[:2]
        matches = depth_pose_correspondences(
            self._depth(i, hw), self.intrinsics[i], self.poses[i], self.intrinsics[j],
            self.poses[j], hw, depth_j=self._depth(j, hw) if self.check_target_depth else None,
            **self.geometry,
        )
        rng = np.random.default_rng([seed, index])
        if self.crop_hw is not None:
            image1, image2, matches = random_crop(
                rng, image1, image2, matches, self.crop_hw, min_positives=self.min_positives,
                max_tries=self.max_tries, name=self._images[i],
            )
        return make_record(rng, image1, image2, matches, self.n_positives)
