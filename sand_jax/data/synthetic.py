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

:func:`write_synthetic_kitti_route` writes a long sequence in the same layout, with the same
cameras and lidar: a drive of any length through streets with turns (a planned route of
straights and alternating right and left bends, facades at varying setbacks, occluders), for
visual odometry and KITTI's 100-800 m segment errors. From the command line::

    python -m sand_jax.data.synthetic --out DIR [--frames 300] [--speed 1.0] [--size 128x416]
        [--seed 0] [--sequence 00] [--cameras 0,1,2,3] [--no-lidar] [--no-occluders]
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from typing import NamedTuple, NoReturn

import cv2
import numpy as np

from sand_jax.data import formats
from sand_jax.data.photos import load_photo

__all__ = [
    "Plane",
    "SyntheticDepthPose",
    "SyntheticKitti",
    "SyntheticScene",
    "ROUTE_DRAW_RANGE",
    "check_destination",
    "check_route",
    "plan_route",
    "route_length",
    "route_poses",
    "write_synthetic_depth_pose",
    "write_synthetic_kitti",
    "write_synthetic_kitti_route",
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
# Bounds of the writers' resource-sized settings: a frame is ray cast at supersample^2 rays per
# pixel, all held at once (about 200 bytes each).
MAX_IMAGE_SIDE = 4096
MAX_SUPERSAMPLE = 8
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
    route: tuple = ()  # the segments driven (write_synthetic_kitti_route); () for the corridor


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


# ----------------------------------------------------------------------- long routes (streets)

# A route segment: ("straight", length_m) or ("turn", angle_deg, radius_m), angle > 0 turning
# right (towards +x from the heading), < 0 left.
RouteSegment = tuple
_TEXTURE_PHOTOS = ("brick", "grass", "gravel", "coins", "moon", "camera", "clock", "astronaut",
                   "rocket", "immunohistochemistry", "retina", "hubble_deep_field", "colorwheel")
# Surfaces farther than this from a camera are not drawn (sky): at 100+ m they are below one
# pixel of disparity at these resolutions, and leaving them out keeps rendering time per frame
# bounded however long the route is.
ROUTE_DRAW_RANGE = 150.0
_FACADE_SETBACK = (6.5, 11.0)  # metres from the road's centre line
_MAX_OCCLUDER_LATERAL = 6.0  # poles, panels and vans stay inside the facades


def check_route(route: list[RouteSegment] | tuple[RouteSegment, ...]) -> tuple[RouteSegment, ...]:
    """Validates a route: a non-empty sequence of ``("straight", length_m)`` and
    ``("turn", angle_deg, radius_m)`` (``0 < |angle| <= 180``, ``radius >= 10`` m so that the
    inner facades stay off the road). Returns it as a tuple of tuples of floats."""
    out = []
    if not isinstance(route, (list, tuple)) or not route:
        raise ValueError(f"route must be a non-empty list of segments; got {route!r}")
    for k, seg in enumerate(route):
        if not isinstance(seg, (list, tuple)) or not seg or seg[0] not in ("straight", "turn"):
            raise ValueError(f"route segment {k} must be ('straight', m) or ('turn', deg, radius_m); got {seg!r}")
        try:
            values = tuple(float(v) for v in seg[1:])
        except (TypeError, ValueError):
            raise ValueError(f"route segment {k} has non-numeric values: {seg!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"route segment {k} has non-finite values: {seg!r}")
        if seg[0] == "straight":
            if len(values) != 1 or values[0] <= 0:
                raise ValueError(f"route segment {k}: a straight needs one length > 0 m; got {seg!r}")
        else:
            if len(values) != 2 or not 0 < abs(values[0]) <= 180 or values[1] < 10:
                raise ValueError(
                    f"route segment {k}: a turn needs 0 < |angle| <= 180 deg and radius >= 10 m; got {seg!r}")
        out.append((seg[0],) + values)
    return tuple(out)


def route_length(route) -> float:
    """Total length in metres of a (checked) route."""
    return float(sum(s[1] if s[0] == "straight" else math.radians(abs(s[1])) * s[2] for s in route))


def _normal(theta: float) -> np.ndarray:
    # The right-hand direction (camera +x) in the x-z plane for heading theta; the forward
    # direction is (sin theta, cos theta): camera +z of _rotation_y(theta).
    return np.array([math.cos(theta), -math.sin(theta)])


def _segment_starts(route) -> list[tuple[float, np.ndarray, float]]:
    """``(arc length, position (x, z), heading)`` at the start of every segment, and at the end."""
    s, p, theta = 0.0, np.zeros(2), 0.0
    out = [(s, p.copy(), theta)]
    for seg in route:
        if seg[0] == "straight":
            p = p + seg[1] * np.array([math.sin(theta), math.cos(theta)])
            s += seg[1]
        else:
            sigma, radius, phi = math.copysign(1.0, seg[1]), seg[2], math.radians(abs(seg[1]))
            c = p + sigma * radius * _normal(theta)
            theta = theta + sigma * phi
            p = c - sigma * radius * _normal(theta)
            s += phi * radius
        out.append((s, p.copy(), theta))
    return out


def route_poses(route, n_frames: int, speed: float) -> np.ndarray:
    """Poses of cam0 driven along ``route`` at ``speed`` metres per frame, from the origin with
    heading +z, on the road's centre line at camera height (planar motion, yaw = the tangent).

    Args:
      route: segments (see :func:`check_route`).
      n_frames: frames, the last at arc length ``(n_frames - 1) * speed``, within the route.
      speed: metres of arc length per frame, > 0.

    Returns:
      ``(n_frames, 4, 4)`` float64 cam0_i -> world (= cam0 of frame 0).
    """
    route = check_route(route)
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1; got {n_frames}")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be > 0 m per frame; got {speed}")
    total = route_length(route)
    if (n_frames - 1) * speed > total + 1e-9:
        raise ValueError(
            f"route is {total:.1f} m long, shorter than {n_frames} frames at {speed:g} m per frame")
    starts = _segment_starts(route)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    k = 0
    for i in range(n_frames):
        s = i * speed
        while k + 1 < len(route) and s > starts[k + 1][0]:
            k += 1
        s0, p0, theta0 = starts[k]
        seg, ds = route[k], min(s - s0, route_length([route[k]]))
        if seg[0] == "straight":
            theta, p = theta0, p0 + ds * np.array([math.sin(theta0), math.cos(theta0)])
        else:
            sigma, radius = math.copysign(1.0, seg[1]), seg[2]
            c = p0 + sigma * radius * _normal(theta0)
            theta = theta0 + sigma * ds / radius
            p = c - sigma * radius * _normal(theta)
        poses[i, :3, :3] = _rotation_y(theta)
        poses[i, :3, 3] = [p[0], 0.0, p[1]]
    return poses


def plan_route(length_m: float, seed: int = 0) -> tuple[RouteSegment, ...]:
    """A street route at least ``length_m`` long (+ 20 m so that the last frame still looks down
    a street): straights of 30-55 m and turns of 60-90 degrees (radius 15-25 m) alternating
    right and left, so that it never crosses itself. Deterministic in ``seed``."""
    if not (math.isfinite(length_m) and length_m > 0):
        raise ValueError(f"length_m must be > 0; got {length_m}")
    rng = np.random.default_rng([seed, 20190618])
    route: list[RouteSegment] = []
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    need = length_m + 20.0
    while True:
        route.append(("straight", float(round(rng.uniform(30.0, 55.0), 1))))
        if route_length(route) >= need:
            break
        route.append(("turn", float(sign * round(rng.uniform(60.0, 90.0), 1)), float(round(rng.uniform(15.0, 25.0), 1))))
        sign = -sign
    return tuple(route)


def _texture(rng: np.random.Generator, cache: dict[str, np.ndarray]) -> np.ndarray:
    # A random crop, size and mirroring of a bundled photo: every surface has its own texture, so
    # that matching cannot confuse two facades tiled with the same picture.
    name = _TEXTURE_PHOTOS[rng.integers(len(_TEXTURE_PHOTOS))]
    if name not in cache:
        cache[name] = load_photo(name)
    photo = cache[name]
    ph, pw = photo.shape[:2]
    side = int(rng.integers(min(ph, pw) // 3, min(ph, pw) + 1))
    y0, x0 = int(rng.integers(0, ph - side + 1)), int(rng.integers(0, pw - side + 1))
    width = int(rng.integers(96, 193))
    crop = cv2.resize(photo[y0:y0 + side, x0:x0 + side], (width, width), interpolation=cv2.INTER_AREA)
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    return np.ascontiguousarray(crop, np.float32)


def _wall(rng, cache, start_xz, end_xz, height, ppm=None) -> Plane:
    """A vertical rectangle standing on the ground from ``start_xz`` to ``end_xz``."""
    d = np.asarray(end_xz, float) - np.asarray(start_xz, float)
    length = float(np.linalg.norm(d))
    u = np.array([d[0], 0.0, d[1]]) / length
    top = CAMERA_HEIGHT - height
    ppm = float(rng.uniform(20.0, 40.0)) if ppm is None else ppm
    return Plane(np.array([start_xz[0], top, start_xz[1]], float), u, np.array([0.0, 1.0, 0.0]),
                 (length, float(height)), _texture(rng, cache), ppm)


def _build_route_scene(rng: np.random.Generator, route, with_occluders: bool) -> SyntheticScene:
    cache: dict[str, np.ndarray] = {}
    starts = _segment_starts(route)
    planes: list[Plane] = []
    for seg, (_, p0, theta) in zip(route, starts):
        fwd, right = np.array([math.sin(theta), math.cos(theta)]), _normal(theta)
        at = lambda along, lateral: p0 + along * fwd + lateral * right  # noqa: E731
        if seg[0] == "straight":
            length = seg[1]
            for side in (-1.0, 1.0):
                # Blocks of facades at varying setbacks (depth steps), sometimes a gap with a
                # facade farther back, joined by side walls where the setback changes.
                a, prev = 0.0, None
                while a < length - 1e-6:
                    b = min(length, a + rng.uniform(6.0, 16.0))
                    d = rng.uniform(*_FACADE_SETBACK)
                    if rng.uniform() < 0.2:
                        d += rng.uniform(8.0, 15.0)
                    h = rng.uniform(3.5, 11.0)
                    planes.append(_wall(rng, cache, at(a, side * d), at(b, side * d), h))
                    if prev is not None and abs(prev[0] - d) > 1e-6:
                        near_d, near_h = (prev if prev[0] < d else (d, h))
                        planes.append(_wall(rng, cache, at(a, side * near_d), at(a, side * max(prev[0], d)), near_h))
                    prev, a = (d, h), b
            if with_occluders:
                a = rng.uniform(3.0, 10.0)
                while a < length - 3.0:
                    side = 1.0 if rng.uniform() < 0.5 else -1.0
                    kind = rng.integers(3)
                    if kind == 0:  # a pole facing the road, 0.3 m wide
                        lat = rng.uniform(2.6, 3.8)
                        planes.append(_wall(rng, cache, at(a, side * lat), at(a, side * (lat + 0.3)),
                                            rng.uniform(3.0, 5.0), ppm=60.0))
                    elif kind == 1:  # a panel across the view, standing on the ground
                        lat, w = rng.uniform(2.6, 3.6), rng.uniform(1.0, 2.2)
                        planes.append(_wall(rng, cache, at(a, side * lat), at(a, side * (lat + w)),
                                            rng.uniform(1.0, 2.5), ppm=60.0))
                    else:  # a parked van's side, along the road
                        lat = rng.uniform(2.8, 3.5)
                        planes.append(_wall(rng, cache, at(a, side * lat), at(min(a + 4.0, length - 0.5), side * lat),
                                            1.8, ppm=50.0))
                    a += rng.uniform(6.0, 14.0)
        else:
            sigma, radius, phi = math.copysign(1.0, seg[1]), seg[2], math.radians(abs(seg[1]))
            c = p0 + sigma * radius * right
            n_chords = max(1, math.ceil(math.degrees(phi) / 15.0))
            # Facades along the bend as chords of circles about its centre: the outer one at
            # radius R + d, the inner at R - d (chords lie inside their circle, so off the road).
            for rho in (radius + rng.uniform(*_FACADE_SETBACK), radius - min(rng.uniform(*_FACADE_SETBACK), radius - 3.5)):
                pts = [c - sigma * rho * _normal(theta + sigma * phi * j / n_chords) for j in range(n_chords + 1)]
                for q0, q1 in zip(pts[:-1], pts[1:]):
                    planes.append(_wall(rng, cache, q0, q1, rng.uniform(3.5, 11.0)))
    # End walls across the road behind the start and beyond the end, and a ground plane under it all.
    _, p_end, theta_end = starts[-1]
    for p, theta, off in ((np.zeros(2), 0.0, -5.0), (p_end, theta_end, 0.0)):
        fwd, right = np.array([math.sin(theta), math.cos(theta)]), _normal(theta)
        planes.append(_wall(rng, cache, p + off * fwd - 15.0 * right, p + off * fwd + 15.0 * right, 12.0))
    xz = np.array([q for pl in planes for q in (pl.origin[[0, 2]], (pl.origin + pl.size[0] * pl.u)[[0, 2]])])
    lo, hi = xz.min(axis=0) - 40.0, xz.max(axis=0) + 40.0
    ground = cv2.resize(load_photo("gravel"), (256, 256), interpolation=cv2.INTER_AREA)
    planes.insert(0, Plane(np.array([lo[0], CAMERA_HEIGHT, lo[1]]), np.array([1.0, 0.0, 0.0]),
                           np.array([0.0, 0.0, 1.0]), (float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                           np.ascontiguousarray(ground, np.float32), 24.0))
    return SyntheticScene(planes)


def _dot3(d: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``d (N, 3) @ m (P, 3).T`` as three broadcast products: for an inner dimension of 3,
    faster than a BLAS call on a busy machine."""
    return d[:, 0:1] * m[:, 0] + d[:, 1:2] * m[:, 1] + d[:, 2:3] * m[:, 2]


class _PlaneBatch:
    """The planes of a :class:`SyntheticScene` near one viewpoint, cast all at once: the same
    nearest-hit rule as :meth:`SyntheticScene.cast` (ties to the lower index) with the plane loop
    turned into matrix products, for one ray origin."""

    _CHUNK = 16384

    def __init__(self, planes: list[Plane]) -> None:
        self.planes = planes
        self.o = np.stack([p.origin for p in planes])
        self.u = np.stack([p.u for p in planes])
        self.v = np.stack([p.v for p in planes])
        self.n = np.cross(self.u, self.v)
        self.size = np.array([p.size for p in planes], float)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        origin = np.asarray(origin, np.float64).reshape(3)
        dirs = np.asarray(dirs, np.float64)
        n = dirs.shape[0]
        best_t, best, best_ab = np.full(n, np.inf), np.full(n, -1), np.zeros((n, 2))
        rel = self.o - origin
        num, off_a, off_b = (rel * self.n).sum(1), -(rel * self.u).sum(1), -(rel * self.v).sum(1)
        for s in range(0, n, self._CHUNK):
            d = dirs[s:s + self._CHUNK]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = num / _dot3(d, self.n)
            a = off_a + t * _dot3(d, self.u)
            b = off_b + t * _dot3(d, self.v)
            ok = (np.isfinite(t) & (t > 1e-6) & (a >= 0) & (a <= self.size[:, 0])
                  & (b >= 0) & (b <= self.size[:, 1]))
            t = np.where(ok, t, np.inf)
            k = np.argmin(t, axis=1)
            rows = np.arange(d.shape[0])
            tk = t[rows, k]
            hit = np.isfinite(tk)
            best_t[s:s + d.shape[0]] = tk
            best[s:s + d.shape[0]] = np.where(hit, k, -1)
            best_ab[s:s + d.shape[0]] = np.stack([a[rows, k], b[rows, k]], axis=1)
        colour = np.tile(SKY, (n, 1))
        for k, p in enumerate(self.planes):
            sel = best == k
            if sel.any():
                colour[sel] = _sample_tiled(p.texture, best_ab[sel] * p.pixels_per_metre)
        return best_t, best, colour


def _near(scene: SyntheticScene, centre: np.ndarray, forward: np.ndarray | None) -> _PlaneBatch:
    """The planes within :data:`ROUTE_DRAW_RANGE` of ``centre`` (and not wholly behind it, when
    ``forward`` is given: a camera's view; None for the 360-degree lidar)."""
    keep = []
    for p in scene.planes:
        mid = p.origin + 0.5 * p.size[0] * p.u + 0.5 * p.size[1] * p.v
        radius = 0.5 * math.hypot(*p.size)
        rel = mid - centre
        if np.linalg.norm(rel) - radius > ROUTE_DRAW_RANGE:
            continue
        if forward is not None and rel @ forward < -radius:
            continue
        keep.append(p)
    return _PlaneBatch(keep)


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

    f = 0.58 * w
    k = np.array([[f, 0.0, (w - 1) / 2 + 1.3], [0.0, f, (h - 1) / 2 - 0.7], [0.0, 0.0, 1.0]])
    projections = [k @ np.hstack([np.eye(3), np.array(t)[:, None]]) for t in CAMERA_T]
    tilt, _ = cv2.Rodrigues(np.array([0.004, -0.006, 0.003]))
    velo_to_cam0 = np.eye(4)
    velo_to_cam0[:3, :3] = tilt @ _VELO_AXES
    velo_to_cam0[:3, 3] = [0.0, -0.08, -0.27]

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


# ------------------------------------------------------------------------------ command line


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse prints the usage too: one line only
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"--size must be HxW like 128x416, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog="python -m sand_jax.data.synthetic",
        description="Writes a long synthetic KITTI odometry sequence (a drive through textured "
                    "streets with turns, exact poses) for eval.odometry and the KITTI readers.",
    )
    p.add_argument("--out", required=True, help="KITTI odometry root to write (sequences/, poses/); an "
                   "existing sequence or poses file is never overwritten (refused)")
    p.add_argument("--frames", type=int, default=300, help="frames (default 300)")
    p.add_argument("--speed", type=float, default=1.0, help="metres per frame (default 1.0, KITTI's ~10 Hz)")
    p.add_argument("--size", type=_size, default=(128, 416),
                   help=f"image HxW, 8..{MAX_IMAGE_SIDE} px a side (default 128x416)")
    p.add_argument("--seed", type=int, default=0, help="route and scene seed (default 0)")
    p.add_argument("--sequence", default="00", help="sequence name (default 00)")
    p.add_argument("--cameras", default="0,1,2,3",
                   help="image folders to write, e.g. 2,3 for the colour pair only (default 0,1,2,3)")
    p.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=True,
                   help="write velodyne scans (default on)")
    p.add_argument("--occluders", action=argparse.BooleanOptionalAction, default=True,
                   help="poles, panels and vans in front of the facades (default on)")
    p.add_argument("--supersample", type=int, default=2,
                   help=f"rays per pixel side, 1..{MAX_SUPERSAMPLE} (default 2)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m sand_jax.data.synthetic --out DIR [--frames N] ...``: bad input is one line on
    stderr and exit status 2, with nothing written."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", args.sequence):
            raise ValueError(f"--sequence must be a plain name like 00, got {args.sequence!r}")
        try:
            cameras = tuple(int(c) for c in args.cameras.split(","))
        except ValueError:
            raise ValueError(f"--cameras must be numbers 0-3 like 2,3, got {args.cameras!r}") from None
        seq_dir = os.path.join(args.out, "sequences", args.sequence)
        # Everything the writer refuses (frames, speed, size, cameras, supersample, and a
        # destination that is a file, under one, or already holds the sequence or its poses:
        # never overwritten) is refused before its first file is written.
        gt = write_synthetic_kitti_route(
            args.out, sequence=args.sequence, n_frames=args.frames, image_hw=args.size, speed=args.speed,
            seed=args.seed, cameras=cameras, lidar=args.lidar, with_occluders=args.occluders,
            supersample=args.supersample,
        )
    except ValueError as e:
        parser.error(str(e))
    except OSError as e:  # e.g. the disk filled up mid-way
        parser.error(f"cannot write {e.filename or args.out}: {e.strerror or e}")
    length = float(np.linalg.norm(np.diff(gt.poses[:, [0, 2], 3], axis=0), axis=1).sum())
    turns = sum(1 for k, s in enumerate(gt.route) if s[0] == "turn" and route_length(gt.route[:k]) < length)
    print(f"wrote {seq_dir}: {args.frames} frames, {length:.1f} m with {turns} turns, cameras "
          f"{','.join(map(str, sorted(set(cameras))))}{', velodyne' if args.lidar else ''}; poses in "
          f"{os.path.join(args.out, 'poses', args.sequence + '.txt')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
