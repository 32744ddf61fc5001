"""Small synthetic datasets in the real on-disk formats, with exactly known geometry: for tests and demos.

- :func:`write_synthetic_kitti`: a short KITTI odometry sequence in the corridor scene; the
  camera rig moves forward with a slight turn and sideways drift.
- :func:`write_synthetic_kitti_route`: a long KITTI odometry sequence, a drive of any length
  through streets with turns (a planned route of straights and alternating right and left
  bends), for visual odometry and KITTI's 100-800 m segment errors.
- :func:`write_synthetic_depth_pose`: the corridor in the :mod:`sand_jax.data.depth_pose`
  layout (images, z-depth, per-frame intrinsics, camera-to-world poses).

The KITTI writers render the four KITTI cameras (grey 0, 1 and colour 2, 3, same intrinsics,
KITTI-like baselines) and scan a simulated 360-degree lidar, whose points are written in the
velodyne frame (x forward, y left, z up), all in the layout described in
:mod:`sand_jax.data.kitti`. Every writer is deterministic in its seed. The scenes and the ray
casting are :mod:`sand_jax.data.synthetic.render`'s; the route geometry is
:mod:`sand_jax.data.synthetic.routes`'.
"""

from __future__ import annotations

import math
import os
import re
from typing import NamedTuple

import cv2
import numpy as np

from sand_jax.data import formats
from sand_jax.data.synthetic.render import SyntheticScene, _build_route_scene, _build_scene, _lidar, _near, _render
from sand_jax.data.synthetic.routes import RouteSegment, _rotation_y, check_route, plan_route, route_poses

__all__ = [
    "CAMERA_T",
    "MAX_IMAGE_SIDE",
    "MAX_SUPERSAMPLE",
    "SyntheticDepthPose",
    "SyntheticKitti",
    "check_destination",
    "write_synthetic_depth_pose",
    "write_synthetic_kitti",
    "write_synthetic_kitti_route",
]

# cam_k centre offsets in cam0 coordinates are -t_k for P_k = K [I | t_k] (KITTI-like values).
CAMERA_T = (
    (0.0, 0.0, 0.0),
    (-0.537, 0.0, 0.0),
    (0.06, -0.0003, 0.0027),
    (-0.473, 0.002, 0.0037),
)
# Bounds of the writers' resource-sized settings: a frame is ray cast at supersample^2 rays per
# pixel, all held at once (about 200 bytes each).
MAX_IMAGE_SIDE = 4096
MAX_SUPERSAMPLE = 8
# Velodyne -> cam0: axes (cam x, y, z) = (-velo y, -velo z, velo x), a small extra tilt, and
# the lidar 0.08 m above and 0.27 m behind cam0.
_VELO_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


class SyntheticKitti(NamedTuple):
    """What :func:`write_synthetic_kitti` wrote, with the ground truth it was made from."""

    root: str
    sequence: str
    scene: SyntheticScene
    poses: np.ndarray  # (N, 4, 4) cam0_i -> world
    projections: list[np.ndarray]  # P0..P3, (3, 4)
    velo_to_cam0: np.ndarray  # (4, 4)
    image_hw: tuple[int, int]
    route: tuple = ()  # the segments driven (write_synthetic_kitti_route); () for the corridor


def check_destination(root: str | os.PathLike, sequence: str, *, overwrite: bool = False) -> None:
    """Refuses (ValueError, one line naming the path) a KITTI destination that cannot be
    written or would overwrite: ``root``, ``root/sequences``, ``root/sequences/<sequence>`` and
    ``root/poses`` must be folders where they exist (not files, nor under one) and creatable
    and writable where they do not; without ``overwrite``, ``root/poses/<sequence>.txt`` must
    not exist and the sequence folder must be empty. The writers call it before their first
    file, so nothing a user saved is replaced."""
    root = os.fspath(root)
    seq_dir = os.path.join(root, "sequences", sequence)
    poses = os.path.join(root, "poses", f"{sequence}.txt")
    for folder in (root, os.path.join(root, "sequences"), seq_dir, os.path.join(root, "poses")):
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise ValueError(f"{folder} exists and is not a folder")
    ancestor = os.path.abspath(root)
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise ValueError(f"{root} cannot be created: {ancestor} is a file, not a folder")
    for folder in (root, os.path.join(root, "sequences"), seq_dir, os.path.join(root, "poses")):
        existing = folder
        while not os.path.exists(existing):
            existing = os.path.dirname(os.path.abspath(existing))
        if not os.access(existing, os.W_OK | os.X_OK):
            raise ValueError(f"{folder} cannot be written: {existing} is not writable")
    if os.path.isdir(poses):
        raise ValueError(f"{poses} is a folder, where the poses file is to be written")
    if overwrite:
        return
    if os.path.isdir(seq_dir) and os.listdir(seq_dir):
        raise ValueError(f"{seq_dir} exists and is not empty: choose another --out or --sequence "
                         "(nothing is overwritten)")
    if os.path.exists(poses):
        raise ValueError(f"{poses} exists: choose another --out or --sequence (nothing is overwritten)")


def _kitti_rig(h: int, w: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The KITTI-like rig of both writers for ``(h, w)`` images: ``K (3, 3)``, the projections
    ``P0..P3 (3, 4)`` and ``Tr (4, 4)`` (velodyne -> cam0, slightly tilted as a real
    calibration is)."""
    f = 0.58 * w  # KITTI's focal length relative to its image width.
    k = np.array([[f, 0.0, (w - 1) / 2 + 1.3], [0.0, f, (h - 1) / 2 - 0.7], [0.0, 0.0, 1.0]])
    projections = [k @ np.hstack([np.eye(3), np.array(t)[:, None]]) for t in CAMERA_T]
    tilt, _ = cv2.Rodrigues(np.array([0.004, -0.006, 0.003]))
    velo_to_cam0 = np.eye(4)
    velo_to_cam0[:3, :3] = tilt @ _VELO_AXES
    velo_to_cam0[:3, 3] = [0.0, -0.08, -0.27]
    return k, projections, velo_to_cam0


def write_synthetic_kitti(
    root: str | os.PathLike,
    *,
    sequence: str = "00",
    n_frames: int = 6,
    image_hw: tuple[int, int] = (96, 320),
    seed: int = 0,
    with_occluders: bool = True,
    supersample: int = 2,
    speed: float = 0.8,
    overwrite: bool = False,
) -> SyntheticKitti:
    """Renders and writes a synthetic KITTI odometry sequence under ``root``.

    Writes ``root/sequences/<sequence>/{image_0..3/*.png, velodyne/*.bin, calib.txt,
    times.txt}`` and ``root/poses/<sequence>.txt``. The rig moves ``speed`` metres forward per
    frame. Deterministic in ``seed``. ``supersample`` x ``supersample`` rays per pixel
    anti-alias the images. An existing sequence (a non-empty folder or its poses file) is
    refused before anything is written (:func:`check_destination`) unless ``overwrite``.

    Returns the :class:`SyntheticKitti` ground truth (scene, poses, projections, ``Tr``).
    """
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2; got {n_frames}")
    h, w = int(image_hw[0]), int(image_hw[1])
    if h < 8 or w < 8:
        raise ValueError(f"image_hw too small: {image_hw}")
    if max(h, w) > MAX_IMAGE_SIDE:
        raise ValueError(f"image_hw too large: {image_hw} (at most {MAX_IMAGE_SIDE} px a side)")
    if not 1 <= supersample <= MAX_SUPERSAMPLE:
        raise ValueError(f"supersample must be an integer 1..{MAX_SUPERSAMPLE}; got {supersample!r}")
    check_destination(root, sequence, overwrite=overwrite)
    rng = np.random.default_rng([seed, 20190616])
    scene = _build_scene(rng, with_occluders)

    k, projections, velo_to_cam0 = _kitti_rig(h, w)

    yaw_rate = rng.uniform(0.01, 0.02)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for i in range(n_frames):
        poses[i, :3, :3] = _rotation_y(yaw_rate * i)
        poses[i, :3, 3] = [0.15 * math.sin(0.4 * i), 0.02 * math.sin(0.7 * i), speed * i]

    seq_dir = os.path.join(os.fspath(root), "sequences", sequence)
    k_inv = np.linalg.inv(k)
    for i in range(n_frames):
        rot = poses[i, :3, :3]
        for cam, t in enumerate(CAMERA_T):
            centre = poses[i, :3, :3] @ -np.array(t) + poses[i, :3, 3]
            image = _render(scene, k_inv, centre, rot, (h, w), supersample)
            if cam < 2:
                image = cv2.cvtColor(image.astype(np.float32), cv2.COLOR_RGB2GRAY)
            formats.write_image(os.path.join(seq_dir, f"image_{cam}", f"{i:06d}.png"), image)
        velo_to_world = poses[i] @ velo_to_cam0
        points, refl = _lidar(scene, rng, velo_to_world[:3, 3], velo_to_world[:3, :3])
        formats.write_velodyne(
            os.path.join(seq_dir, "velodyne", f"{i:06d}.bin"), np.concatenate([points, refl], axis=1)
        )
    formats.write_kitti_calib(os.path.join(seq_dir, "calib.txt"), projections, velo_to_cam0[:3])
    formats.write_kitti_times(os.path.join(seq_dir, "times.txt"), 0.1036 * np.arange(n_frames))
    formats.write_kitti_poses(os.path.join(os.fspath(root), "poses", f"{sequence}.txt"), poses)
    return SyntheticKitti(os.fspath(root), sequence, scene, poses, projections, velo_to_cam0, (h, w))


class SyntheticDepthPose(NamedTuple):
    """What :func:`write_synthetic_depth_pose` wrote, with its ground truth."""

    root: str
    scene: SyntheticScene
    poses: np.ndarray  # (N, 4, 4) camera-to-world
    intrinsics: np.ndarray  # (N, 3, 3)
    image_hw: tuple[int, int]


def write_synthetic_depth_pose(
    root: str | os.PathLike,
    *,
    n_frames: int = 4,
    image_hw: tuple[int, int] = (64, 160),
    seed: int = 0,
    depth_format: str = "png",
    depth_scale: float = 500.0,
    supersample: int = 2,
) -> SyntheticDepthPose:
    """Writes the corridor scene in the :mod:`sand_jax.data.depth_pose` layout.

    ``rgb/NNNNNN.png``, ``depth/NNNNNN.{png,npy}`` (z-depth at pixel centres; PNG stores
    ``depth * depth_scale`` as uint16, 0 where nothing is hit or out of range),
    ``intrinsics.txt`` (one K per frame: the focal length changes a little per frame so that a
    reader must use each frame's own K) and ``poses.txt`` (camera-to-world, 4x4 per line).
    """
    if depth_format not in ("png", "npy"):
        raise ValueError(f"depth_format must be 'png' or 'npy'; got {depth_format!r}")
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2; got {n_frames}")
    h, w = int(image_hw[0]), int(image_hw[1])
    rng = np.random.default_rng([seed, 20190617])
    scene = _build_scene(rng, with_occluders=True)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    ks = np.zeros((n_frames, 3, 3))
    for i in range(n_frames):
        poses[i, :3, :3] = cv2.Rodrigues(np.array([0.01 * i, -0.02 * i, 0.005 * i]))[0]
        poses[i, :3, 3] = [0.2 * i, -0.05 * i, 1.0 * i + 0.5]
        f = 0.6 * w * (1 + 0.02 * i)
        ks[i] = [[f, 0, (w - 1) / 2 + 0.4 * i], [0, f * 1.01, (h - 1) / 2 - 0.3 * i], [0, 0, 1]]
    root = os.fspath(root)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)], axis=1)
    for i in range(n_frames):
        k_inv, rot, centre = np.linalg.inv(ks[i]), poses[i, :3, :3], poses[i, :3, 3]
        formats.write_image(os.path.join(root, "rgb", f"{i:06d}.png"),
                            _render(scene, k_inv, centre, rot, (h, w), supersample))
        # Unnormalised rays K^-1 (x, y, 1) have camera z = 1, so the hit parameter is z-depth.
        z, _, _ = scene.cast(centre, pix @ k_inv.T @ rot.T)
        z = np.where(np.isfinite(z), z, 0.0).reshape(h, w)
        os.makedirs(os.path.join(root, "depth"), exist_ok=True)
        if depth_format == "png":
            raw = np.round(z * depth_scale)
            raw[(raw > 65535) | (raw < 0)] = 0
            cv2.imwrite(os.path.join(root, "depth", f"{i:06d}.png"), raw.astype(np.uint16))
        else:
            np.save(os.path.join(root, "depth", f"{i:06d}.npy"), z.astype(np.float32))
    with open(os.path.join(root, "intrinsics.txt"), "w") as f:
        f.write("# K row-major, one line per frame\n")
        f.writelines(" ".join(f"{v:.12e}" for v in k.ravel()) + "\n" for k in ks)
    with open(os.path.join(root, "poses.txt"), "w") as f:
        f.write("# camera-to-world 4x4 row-major, one line per frame\n")
        f.writelines(" ".join(f"{v:.12e}" for v in m.ravel()) + "\n" for m in poses)
    return SyntheticDepthPose(root, scene, poses, ks, (h, w))



def _parse_cameras(cameras) -> tuple[int, ...]:
    try:
        out = tuple(sorted({int(c) for c in cameras}))
    except (TypeError, ValueError):
        raise ValueError(f"cameras must be numbers 0-3; got {cameras!r}") from None
    if not out or not all(0 <= c <= 3 for c in out):
        raise ValueError(f"cameras must be a non-empty set of numbers 0-3; got {cameras!r}")
    return out


def write_synthetic_kitti_route(
    root: str | os.PathLike,
    *,
    sequence: str = "00",
    n_frames: int = 300,
    image_hw: tuple[int, int] = (128, 416),
    speed: float = 1.0,
    seed: int = 0,
    route: list[RouteSegment] | tuple[RouteSegment, ...] | None = None,
    cameras: tuple[int, ...] = (0, 1, 2, 3),
    lidar: bool = True,
    with_occluders: bool = True,
    supersample: int = 2,
    overwrite: bool = False,
) -> SyntheticKitti:
    """Renders and writes a long synthetic KITTI odometry sequence: a drive through streets.

    The rig drives along ``route`` (default :func:`plan_route` of ``(n_frames - 1) * speed`` m
    from ``seed``: straights and right and left turns) on the road's centre line,
    ``speed`` metres per frame (KITTI drives about 1 m per frame at 10 Hz). The streets have
    a ground plane, facades in blocks at 6.5-11 m from the centre line (some set back 8-15 m
    more, with side walls where the setback changes), facades along the bends, and, unless
    ``with_occluders`` is False, poles, panels and parked vans 2.6-6 m from the centre line that
    occlude the facades. Every surface has its own crop of a bundled photo. Surfaces beyond
    :data:`ROUTE_DRAW_RANGE` metres are not drawn. Same cameras, calibration, lidar and layout
    as :func:`write_synthetic_kitti`; ``cameras`` limits the image folders written (e.g.
    ``(2, 3)``, the colour pair) and ``lidar=False`` skips the velodyne scans, both to save
    time. Deterministic in ``seed``. An existing sequence (a non-empty folder or its poses
    file) is refused before anything is written (:func:`check_destination`) unless
    ``overwrite``.

    Returns the :class:`SyntheticKitti` ground truth, its ``route`` filled in.
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 2:
        raise ValueError(f"n_frames must be an integer >= 2; got {n_frames!r}")
    h, w = int(image_hw[0]), int(image_hw[1])
    if h < 8 or w < 8:
        raise ValueError(f"image_hw too small: {image_hw}")
    if max(h, w) > MAX_IMAGE_SIDE:
        raise ValueError(f"image_hw too large: {image_hw} (at most {MAX_IMAGE_SIDE} px a side)")
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be > 0 m per frame; got {speed!r}")
    if (isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer))
            or not 1 <= supersample <= MAX_SUPERSAMPLE):
        raise ValueError(f"supersample must be an integer >= 1 and at most {MAX_SUPERSAMPLE}; got {supersample!r}")
    cams = _parse_cameras(cameras)
    route = plan_route((n_frames - 1) * speed, seed) if route is None else check_route(route)
    poses = route_poses(route, n_frames, speed)  # also checks that the route is long enough
    if not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*", str(sequence)):
        raise ValueError(f"sequence must be a plain name like 00, got {sequence!r}")
    check_destination(root, sequence, overwrite=overwrite)
    rng = np.random.default_rng([seed, 20190619])
    scene = _build_route_scene(rng, route, with_occluders)

    k, projections, velo_to_cam0 = _kitti_rig(h, w)

    seq_dir = os.path.join(os.fspath(root), "sequences", sequence)
    k_inv = np.linalg.inv(k)
    for i in range(n_frames):
        rot = poses[i, :3, :3]
        view = _near(scene, poses[i, :3, 3], rot[:, 2])
        for cam in cams:
            centre = rot @ -np.array(CAMERA_T[cam]) + poses[i, :3, 3]
            image = _render(view, k_inv, centre, rot, (h, w), supersample)
            if cam < 2:
                image = cv2.cvtColor(image.astype(np.float32), cv2.COLOR_RGB2GRAY)
            formats.write_image(os.path.join(seq_dir, f"image_{cam}", f"{i:06d}.png"), image)
        if lidar:
            velo_to_world = poses[i] @ velo_to_cam0
            points, refl = _lidar(_near(scene, velo_to_world[:3, 3], None), rng,
                                  velo_to_world[:3, 3], velo_to_world[:3, :3])
            formats.write_velodyne(os.path.join(seq_dir, "velodyne", f"{i:06d}.bin"),
                                   np.concatenate([points, refl], axis=1))
    formats.write_kitti_calib(os.path.join(seq_dir, "calib.txt"), projections, velo_to_cam0[:3])
    formats.write_kitti_times(os.path.join(seq_dir, "times.txt"), 0.1036 * np.arange(n_frames))
    formats.write_kitti_poses(os.path.join(os.fspath(root), "poses", f"{sequence}.txt"), poses)
    return SyntheticKitti(os.fspath(root), sequence, scene, poses, projections, velo_to_cam0, (h, w), route)
