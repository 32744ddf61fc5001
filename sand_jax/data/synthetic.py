"""A small synthetic KITTI odometry sequence with exactly known geometry, for tests and demos.

The scene is a corridor of textured planes in world coordinates (= cam0 of frame 0: x right,
y down, z forward): a ground plane 1.65 m below the camera, side walls at x = +-5 m, a far
wall, and (optionally) two upright panels that occlude the walls and each other as the camera
moves. Textures are bundled training photos, tiled. A camera rig moves forward with a slight
turn and sideways drift; each frame is rendered by per-pixel ray casting for the four KITTI
cameras (grey 0, 1 and colour 2, 3, same intrinsics, KITTI-like baselines) and scanned by a
simulated 360-degree lidar (48 beams from -20 to +3 degrees elevation), whose points are the
nearest surface hits, in the velodyne frame (x forward, y left, z up). Everything is written
in the KITTI odometry layout described in :mod:`sand_jax.data.kitti`.
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import cv2
import numpy as np

from sand_jax.data import formats
from sand_jax.data.photos import load_photo

__all__ = [
    "Plane",
    "SyntheticDepthPose",
    "SyntheticKitti",
    "SyntheticScene",
    "write_synthetic_depth_pose",
    "write_synthetic_kitti",
]

SKY = np.array([0.6, 0.75, 0.95], np.float32)
CAMERA_HEIGHT = 1.65
# cam_k centre offsets in cam0 coordinates are -t_k for P_k = K [I | t_k] (KITTI-like values).
CAMERA_T = (
    (0.0, 0.0, 0.0),
    (-0.537, 0.0, 0.0),
    (0.06, -0.0003, 0.0027),
    (-0.473, 0.002, 0.0037),
)
# Velodyne -> cam0: axes (cam x, y, z) = (-velo y, -velo z, velo x), a small extra tilt, and
# the lidar 0.08 m above and 0.27 m behind cam0.
_VELO_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


class Plane(NamedTuple):
    """A textured rectangle ``origin + a * u + b * v``, ``0 <= a <= size[0]``, ``0 <= b <= size[1]``."""

    origin: np.ndarray  # (3,)
    u: np.ndarray  # (3,) unit
    v: np.ndarray  # (3,) unit, orthogonal to u
    size: tuple[float, float]  # metres along u, v
    texture: np.ndarray  # (Ht, Wt, 3) float32
    pixels_per_metre: float


def _sample_tiled(texture: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``xy (N, 2)`` texel coordinates in a texture tiled over the plane."""
    th, tw = texture.shape[:2]
    x0, y0 = np.floor(xy[:, 0]), np.floor(xy[:, 1])
    fx, fy = (xy[:, 0] - x0)[:, None], (xy[:, 1] - y0)[:, None]
    xa, ya = x0.astype(np.int64) % tw, y0.astype(np.int64) % th
    xb, yb = (xa + 1) % tw, (ya + 1) % th
    return (
        texture[ya, xa] * (1 - fx) * (1 - fy) + texture[ya, xb] * fx * (1 - fy)
        + texture[yb, xa] * (1 - fx) * fy + texture[yb, xb] * fx * fy
    ).astype(np.float32)


class SyntheticScene:
    """A set of planes with nearest-hit ray casting (the generator's ground truth)."""

    def __init__(self, planes: list[Plane]) -> None:
        self.planes = planes

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hits of rays ``origins + t * dirs`` (``(N, 3)`` each, t > 1e-6).

        Returns ``(t (N,), plane index (N,) int, -1 for no hit, colour (N, 3) float32)``; the
        hit point is ``origins + t * dirs`` (t is ``inf`` where nothing is hit).
        """
        origins = np.broadcast_to(np.asarray(origins, np.float64), np.shape(dirs))
        dirs = np.asarray(dirs, np.float64)
        n = dirs.shape[0]
        best_t = np.full(n, np.inf)
        best = np.full(n, -1)
        best_ab = np.zeros((n, 2))
        for k, p in enumerate(self.planes):
            normal = np.cross(p.u, p.v)
            denom = dirs @ normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((p.origin - origins) @ normal) / denom
            hit = origins + t[:, None] * dirs
            a = (hit - p.origin) @ p.u
            b = (hit - p.origin) @ p.v
            ok = (
                np.isfinite(t) & (t > 1e-6) & (t < best_t)
                & (a >= 0) & (a <= p.size[0]) & (b >= 0) & (b <= p.size[1])
            )
            best_t[ok], best[ok] = t[ok], k
            best_ab[ok] = np.stack([a[ok], b[ok]], axis=1)
        colour = np.tile(SKY, (n, 1))
        for k, p in enumerate(self.planes):
            sel = best == k
            if sel.any():
                colour[sel] = _sample_tiled(p.texture, best_ab[sel] * p.pixels_per_metre)
        return best_t, best, colour


class SyntheticKitti(NamedTuple):
    """What :func:`write_synthetic_kitti` wrote, with the ground truth it was made from."""

    root: str
    sequence: str
    scene: SyntheticScene
    poses: np.ndarray  # (N, 4, 4) cam0_i -> world
    projections: list[np.ndarray]  # P0..P3, (3, 4)
    velo_to_cam0: np.ndarray  # (4, 4)
    image_hw: tuple[int, int]


def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rect(origin, u, v, size, photo, ppm) -> Plane:
    return Plane(np.array(origin, float), np.array(u, float), np.array(v, float), size, photo, ppm)


def _build_scene(rng: np.random.Generator, with_occluders: bool) -> SyntheticScene:
    # Textures are downsized so that a texel covers a few centimetres (less aliasing).
    def tex(name: str, width: int) -> np.ndarray:
        photo = load_photo(name)
        h = round(photo.shape[0] * width / photo.shape[1])
        return np.ascontiguousarray(cv2.resize(photo, (width, h), interpolation=cv2.INTER_AREA))

    top = -3.0
    depth = CAMERA_HEIGHT - top
    planes = [
        _rect((-6, CAMERA_HEIGHT, -5), (1, 0, 0), (0, 0, 1), (12, 95), tex("immunohistochemistry", 256), 24.0),
        _rect((-5, top, -5), (0, 0, 1), (0, 1, 0), (95, depth), tex("astronaut", 256), 40.0),
        _rect((5, top, -5), (0, 0, 1), (0, 1, 0), (95, depth), tex("rocket", 256), 40.0),
        _rect((-6, top, 90), (1, 0, 0), (0, 1, 0), (12, depth), tex("hubble_deep_field", 256), 20.0),
    ]
    if with_occluders:
        x0 = -1.6 + rng.uniform(-0.2, 0.2)
        planes.append(_rect((x0, -0.6, 11), (1, 0, 0), (0, 1, 0), (1.6, CAMERA_HEIGHT + 0.6),
                            tex("retina", 128), 60.0))
        x1 = 1.4 + rng.uniform(-0.2, 0.2)
        planes.append(_rect((x1, -1.2, 16), (1, 0, 0), (0, 1, 0), (0.7, CAMERA_HEIGHT + 1.2),
                            tex("colorwheel", 128), 60.0))
    return SyntheticScene(planes)


def _render(scene, k_inv, centre_w, rot_w, hw, supersample) -> np.ndarray:
    h, w = hw
    s = supersample
    # Sub-pixel sample positions inside each pixel, centred on the pixel centre.
    offs = (np.arange(s) + 0.5) / s - 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xs = np.broadcast_to(xs[:, :, None, None] + offs[None, None, None, :], (h, w, s, s)).reshape(-1)
    ys = np.broadcast_to(ys[:, :, None, None] + offs[None, None, :, None], (h, w, s, s)).reshape(-1)
    dirs = np.stack([xs, ys, np.ones_like(xs)], axis=1) @ k_inv.T @ rot_w.T
    _, _, colour = scene.cast(centre_w, dirs)
    return colour.reshape(h, w, s * s, 3).mean(axis=2)


def _lidar(scene, rng, centre_w, velo_to_world_rot) -> tuple[np.ndarray, np.ndarray]:
    elev = np.radians(np.linspace(-20.0, 3.0, 48))
    azim = np.radians(np.arange(0.0, 360.0, 360.0 / 1024)) + rng.uniform(0, 0.3e-2)
    el, az = np.meshgrid(elev, azim, indexing="ij")
    dirs_v = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    t, hit, colour = scene.cast(centre_w, dirs_v @ velo_to_world_rot.T)
    ok = (hit >= 0) & (t < 120.0)
    points_v = dirs_v[ok] * t[ok, None]
    reflectance = colour[ok].mean(axis=1, keepdims=True)
    return points_v, reflectance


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
) -> SyntheticKitti:
    """Renders and writes a synthetic KITTI odometry sequence under ``root``.

    Writes ``root/sequences/<sequence>/{image_0..3/*.png, velodyne/*.bin, calib.txt,
    times.txt}`` and ``root/poses/<sequence>.txt``. The rig moves ``speed`` metres forward per
    frame. Deterministic in ``seed``. ``supersample`` x ``supersample`` rays per pixel
    anti-alias the images.

    Returns the :class:`SyntheticKitti` ground truth (scene, poses, projections, ``Tr``).
    """
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2; got {n_frames}")
    h, w = int(image_hw[0]), int(image_hw[1])
    if h < 8 or w < 8:
        raise ValueError(f"image_hw too small: {image_hw}")
    rng = np.random.default_rng([seed, 20190616])
    scene = _build_scene(rng, with_occluders)

    f = 0.58 * w  # KITTI's focal length relative to its image width.
    k = np.array([[f, 0.0, (w - 1) / 2 + 1.3], [0.0, f, (h - 1) / 2 - 0.7], [0.0, 0.0, 1.0]])
    projections = [k @ np.hstack([np.eye(3), np.array(t)[:, None]]) for t in CAMERA_T]
    tilt, _ = cv2.Rodrigues(np.array([0.004, -0.006, 0.003]))
    velo_to_cam0 = np.eye(4)
    velo_to_cam0[:3, :3] = tilt @ _VELO_AXES
    velo_to_cam0[:3, 3] = [0.0, -0.08, -0.27]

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
