"""KITTI odometry: temporal pairs of one camera with lidar correspondences (the paper's data).

Expected layout (the official ``data_odometry_{color,gray,velodyne,calib,poses}`` archives
unpacked into one ``root``)::

    root/
      sequences/00/
        image_0/000000.png ...   grey left     (cameras 0, 1: replicated to RGB)
        image_1/000000.png ...   grey right
        image_2/000000.png ...   colour left   (the default camera)
        image_3/000000.png ...   colour right
        velodyne/000000.bin ...  float32 (x, y, z, reflectance) per point, velodyne frame
        calib.txt                P0..P3 (3x4) and Tr (3x4, velodyne -> cam0)
        times.txt                one timestamp per frame
      poses/00.txt               one 3x4 per frame: cam0 of frame i -> cam0 of frame 0

Only the chosen camera's image folder, ``velodyne``, ``calib.txt``, ``times.txt`` and the
pose file are needed. The layout is checked when the source is built (missing files, a
sequence without poses, image / scan / pose / time counts that differ), with a
:class:`DataError` naming the path; files that turn out corrupt later raise it from ``get``
(which training skips: :func:`sand_jax.data.sampling.sample_record`).

Correspondences for a pair (i, j): every lidar point q of scan i goes to cam0 of frame i
(``Tr q``), to cam0 of frame j (``pose_j^-1 pose_i Tr q``), and into camera k's image at both
frames with ``P_k`` (``P_k = K_k [I | t_k]`` acts on cam0 coordinates; its last column holds
the stereo baseline). A point is kept when it is in front of both cameras (depth >
``min_depth``), inside both images and passes the z-buffer test
(:func:`sand_jax.geometry.zbuffer_visible`) in both views against all of scan i's projected
points. Surfaces the lidar did not see from frame i cannot occlude anything: the test is only
as good as the scan's coverage.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sand_jax.data import formats
from sand_jax.data.record import DataError, PairRecord, make_record, random_crop
from sand_jax.geometry import (
    in_image_mask,
    invert_rigid,
    positive_depth_mask,
    project_points,
    transform_points,
    zbuffer_visible,
)

__all__ = ["KittiOdometry", "kitti_correspondences"]


class _Sequence(NamedTuple):
    name: str
    images: list[str]
    scans: list[str]
    projection: np.ndarray  # (3, 4) P_k of the chosen camera.
    velo_to_cam0: np.ndarray  # (4, 4)
    poses: np.ndarray  # (N, 4, 4) cam0_i -> cam0_0


def _listing(folder: str, ext: str) -> list[str]:
    if not os.path.isdir(folder):
        raise DataError(f"missing folder: {folder}")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(ext))
    if not names:
        raise DataError(f"no *{ext} files in {folder}")
    return names


def _load_sequence(root: str, name: str, camera: int) -> _Sequence:
    seq_dir = os.path.join(root, "sequences", name)
    if not os.path.isdir(seq_dir):
        raise DataError(f"missing sequence folder: {seq_dir}")
    image_dir = os.path.join(seq_dir, f"image_{camera}")
    velo_dir = os.path.join(seq_dir, "velodyne")
    images = _listing(image_dir, ".png")
    scans = _listing(velo_dir, ".bin")
    if len(images) != len(scans):
        raise DataError(
            f"{image_dir} has {len(images)} images but {velo_dir} has {len(scans)} scans"
        )
    stems_i = [os.path.splitext(n)[0] for n in images]
    stems_s = [os.path.splitext(n)[0] for n in scans]
    if stems_i != stems_s:
        bad = next(a for a, b in zip(stems_i, stems_s) if a != b)
        raise DataError(f"{image_dir} and {velo_dir} disagree on frame names (first: {bad})")
    pose_path = os.path.join(root, "poses", f"{name}.txt")
    if not os.path.isfile(pose_path):
        raise DataError(
            f"sequence {name} has no poses ({pose_path} missing; KITTI publishes poses for "
            "sequences 00-10 only)"
        )
    poses = formats.read_kitti_poses(pose_path)
    times = formats.read_kitti_times(os.path.join(seq_dir, "times.txt"))
    for what, count, path in (("poses", len(poses), pose_path),
                              ("times", len(times), os.path.join(seq_dir, "times.txt"))):
        if count != len(images):
            raise DataError(f"{path} has {count} {what} for {len(images)} frames in {image_dir}")
    calib = formats.read_kitti_calib(os.path.join(seq_dir, "calib.txt"))
    tr = np.vstack([calib["Tr"], [0.0, 0.0, 0.0, 1.0]])
    return _Sequence(
        name,
        [os.path.join(image_dir, n) for n in images],
        [os.path.join(velo_dir, n) for n in scans],
        calib[f"P{camera}"],
        tr,
        poses,
    )


def kitti_correspondences(
    points_velo: np.ndarray,
    *,
    projection: np.ndarray,
    velo_to_cam0: np.ndarray,
    pose_i: np.ndarray,
    pose_j: np.ndarray,
    image_hw: tuple[int, int],
    occlusion_radius: int | None = 3,
    depth_tolerance: float = 0.05,
    min_depth: float = 0.5,
) -> np.ndarray:
    """Lidar correspondences between frames i and j of one KITTI camera.

    Args:
      points_velo: ``(N, 3+)`` scan of frame i in the velodyne frame (extra columns ignored).
      projection: ``(3, 4)`` ``P_k`` of the camera (acts on cam0 coordinates).
      velo_to_cam0: ``(4, 4)`` or ``(3, 4)`` ``Tr``.
      pose_i, pose_j: ``(4, 4)`` cam0 of frame i / j -> world (cam0 of frame 0).
      image_hw: ``(H, W)`` of both images.
      occlusion_radius: z-buffer neighbourhood in pixels; None disables the occlusion test.
      depth_tolerance: relative depth tolerance of the z-buffer test.
      min_depth: minimum depth in both cameras.

    Returns:
      ``(M, 4)`` float64 rows ``(x_i, y_i, x_j, y_j)``.
    """
    points_velo = np.asarray(points_velo)
    if points_velo.ndim != 2 or points_velo.shape[1] < 3:
        raise ValueError(f"points_velo must be (N, 3+); got {points_velo.shape}")
    cam_i = transform_points(velo_to_cam0, points_velo[:, :3])
    cam_j = transform_points(invert_rigid(pose_j) @ np.asarray(pose_i, np.float64), cam_i)
    uv_i, depth_i = project_points(projection, cam_i)
    uv_j, depth_j = project_points(projection, cam_j)
    keep = (
        positive_depth_mask(depth_i, min_depth=min_depth)
        & positive_depth_mask(depth_j, min_depth=min_depth)
        & in_image_mask(uv_i, image_hw)
        & in_image_mask(uv_j, image_hw)
    )
    if occlusion_radius is not None:
        # Every point in front of a camera may occlude, not only those seen in both views.
        for uv, depth in ((uv_i, depth_i), (uv_j, depth_j)):
            front = positive_depth_mask(depth, min_depth=min_depth)
            visible = np.zeros_like(keep)
            visible[front] = zbuffer_visible(
                uv[front], depth[front], image_hw, radius=occlusion_radius,
                depth_tolerance=depth_tolerance,
            )
            keep &= visible
    return np.concatenate([uv_i[keep], uv_j[keep]], axis=1)


class KittiOdometry:
    """KITTI odometry pairs ``(i, j)``, ``j - i`` in ``frame_gap``, of one camera (``PairSource``).

    Args:
      root: dataset root (see the module docstring for the layout).
      sequences: sequence names, e.g. ``('00',)`` (the paper trains on 00).
      camera: 0-3; 2 (left colour) by default. Grey cameras are replicated to RGB.
      frame_gap: inclusive ``(lo, hi)`` range of ``j - i``.
      n_positives: matches per record.
      crop_hw: if given, a random window of this size (the same in both images) is cropped,
        which also makes sequences of different image sizes batchable; None keeps full images.
      min_positives: a crop leaving fewer matches is redrawn (up to ``max_tries``).
      occlusion_radius, depth_tolerance, min_depth: see :func:`kitti_correspondences`.
      max_tries: crop draws per record.

    ``len()`` is the number of pairs; index ``i`` reads pair ``i % len`` (pairs ordered by
    sequence, then first frame, then gap) and draws the crop and the subset of matches from
    ``np.random.default_rng([seed, i])``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        sequences: Sequence[str] = ("00",),
        *,
        camera: int = 2,
        frame_gap: tuple[int, int] = (1, 3),
        n_positives: int = 2048,
        crop_hw: tuple[int, int] | None = None,
        min_positives: int = 64,
        occlusion_radius: int | None = 3,
        depth_tolerance: float = 0.05,
        min_depth: float = 0.5,
        max_tries: int = 8,
    ) -> None:
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise DataError(f"missing KITTI root folder: {root}")
        if camera not in (0, 1, 2, 3):
            raise ValueError(f"camera must be 0, 1, 2 or 3; got {camera}")
        if isinstance(sequences, str) or len(sequences) == 0:
            raise ValueError(f"sequences must be a non-empty list of names; got {sequences!r}")
        lo, hi = frame_gap
        if not 1 <= lo <= hi:
            raise ValueError(f"frame_gap must satisfy 1 <= lo <= hi; got {frame_gap}")
        if n_positives < 1 or min_positives < 0 or max_tries < 1:
            raise ValueError("need n_positives >= 1, min_positives >= 0 and max_tries >= 1")
        if crop_hw is not None and (len(crop_hw) != 2 or min(crop_hw) < 1):
            raise ValueError(f"crop_hw must be None or (H, W); got {crop_hw}")
        self.root = root
        self.camera = camera
        self.n_positives = int(n_positives)
        self.crop_hw = None if crop_hw is None else (int(crop_hw[0]), int(crop_hw[1]))
        self.min_positives = int(min_positives)
        self.max_tries = int(max_tries)
        self.geometry = dict(
            occlusion_radius=occlusion_radius, depth_tolerance=depth_tolerance,
            min_depth=min_depth,
        )
        self._sequences = [_load_sequence(root, str(s), camera) for s in sequences]
        self._pairs = [
            (s, i, i + gap)
            for s, seq in enumerate(self._sequences)
            for i in range(len(seq.images))
            for gap in range(lo, hi + 1)
            if i + gap < len(seq.images)
        ]
        if not self._pairs:
            raise DataError(f"no frame pairs with gaps {frame_gap} in sequences {list(sequences)} of {root}")

    def __len__(self) -> int:
        return len(self._pairs)

    def pair(self, index: int) -> tuple[str, int, int]:
        """``(sequence, i, j)`` of record ``index``."""
        s, i, j = self._pairs[index % len(self._pairs)]
        return self._sequences[s].name, i, j

    def get(self, seed: int, index: int) -> PairRecord:
        if index < 0:
            raise ValueError(f"index must be >= 0; got {index}")
        s, i, j = self._pairs[index % len(self._pairs)]
        seq = self._sequences[s]
        image1 = formats.read_image(seq.images[i])
        image2 = formats.read_image(seq.images[j])
        if image1.shape != image2.shape:
            raise DataError(f"{seq.images[i]} and {seq.images[j]} differ in size")
        matches = kitti_correspondences(
            formats.read_velodyne(seq.scans[i]),
            projection=seq.projection,
            velo_to_cam0=seq.velo_to_cam0,
            pose_i=seq.poses[i],
            pose_j=seq.poses[j],
            image_hw=image1.shape[:2],
            **self.geometry,
        )
        rng = np.random.default_rng([seed, index])
        if self.crop_hw is not None:
            image1, image2, matches = random_crop(
                rng, image1, image2, matches, self.crop_hw, min_positives=self.min_positives,
                max_tries=self.max_tries, name=seq.images[i],
            )
        return make_record(rng, image1, image2, matches, self.n_positives)
