"""Ray casting of textured plane scenes: the ground truth of the synthetic KITTI-layout writers.

A scene is a list of textured rectangles (:class:`Plane`) in world coordinates (= cam0 of
frame 0: x right, y down, z forward); a ray's colour is its nearest hit's bilinear texel of a
photo tiled over the plane, or the sky. Two scenes are built here, both from bundled photos:

- the corridor: a ground plane :data:`CAMERA_HEIGHT` below the camera, side walls at
  x = +-5 m, a far wall and (optionally) two upright panels that occlude the walls and each
  other as the camera moves;
- the streets along a route (:mod:`sand_jax.data.synthetic.routes`): facades in blocks at
  varying setbacks, facades along the bends, end walls, a ground plane and (optionally) poles,
  panels and parked vans; every surface has its own crop of a photo.

A camera view is rendered by per-pixel ray casting (supersampled); the simulated 360-degree
lidar (48 beams from -20 to +3 degrees elevation) returns the nearest surface hits in the
velodyne frame. Street scenes are cast only against the planes within
:data:`ROUTE_DRAW_RANGE` of the viewpoint, so a frame costs the same however long the route is.
The writers (:mod:`sand_jax.data.synthetic.writers`) place the cameras and write the files.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from sand_jax.data.photos import load_photo
from sand_jax.data.synthetic.routes import _normal, _segment_starts

__all__ = ["CAMERA_HEIGHT", "ROUTE_DRAW_RANGE", "SKY", "Plane", "SyntheticScene"]

SKY = np.array([0.6, 0.75, 0.95], np.float32)
CAMERA_HEIGHT = 1.65
_TEXTURE_PHOTOS = ("brick", "grass", "gravel", "coins", "moon", "camera", "clock", "astronaut",
                   "rocket", "immunohistochemistry", "retina", "hubble_deep_field", "colorwheel")
# Surfaces farther than this from a camera are not drawn (sky): at 100+ m they are below one
# pixel of disparity at these resolutions, and leaving them out keeps rendering time per frame
# bounded however long the route is.
ROUTE_DRAW_RANGE = 150.0
_FACADE_SETBACK = (6.5, 11.0)  # metres from the road's centre line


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


def _shade(planes: list[Plane], best: np.ndarray, best_ab: np.ndarray) -> np.ndarray:
    """``(N, 3)`` colours of ray hits: plane ``best[i]``'s texture at its plane coordinates
    ``best_ab[i]`` (metres), the sky where ``best[i]`` is -1 (both casters share it)."""
    colour = np.tile(SKY, (best.shape[0], 1))
    for k, p in enumerate(planes):
        sel = best == k
        if sel.any():
            colour[sel] = _sample_tiled(p.texture, best_ab[sel] * p.pixels_per_metre)
    return colour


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
        return best_t, best, _shade(self.planes, best, best_ab)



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
        return best_t, best, _shade(self.planes, best, best_ab)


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
