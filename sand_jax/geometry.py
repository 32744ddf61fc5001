"""Correspondence geometry in plain numpy.

Conventions used throughout the project: image points are ``(x, y)`` with x to the right, y down
and pixel centres at integer coordinates, so a ``W x H`` image spans ``[-0.5, W - 0.5]`` and a
point is *inside* (every bilinear tap defined) when ``0 <= x <= W - 1`` and ``0 <= y <= H - 1``.
Camera frames are right-handed with x right, y down, z forward (the KITTI / OpenCV convention),
so a point is in front of a camera when its depth (camera z) is positive.

Projection follows the paper (eq. 3-4): ``p = K [R|t] q`` for a homogeneous world point ``q``,
where ``[R|t]`` maps world to camera coordinates. Poses handed around as 4x4 matrices say which
way they map in their name: ``cam_from_world`` maps world points into the camera,
``world_from_cam`` (a "camera-to-world pose") the other way.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "apply_homography",
    "backproject_depth",
    "depth_map_visible",
    "disparity_correspondences",
    "flow_correspondences",
    "in_image_mask",
    "invert_rigid",
    "positive_depth_mask",
    "project_points",
    "projection_matrix",
    "rigid_transform",
    "scale_points",
    "transform_points",
    "zbuffer_visible",
]


def _points(points: np.ndarray, dim: int, name: str = "points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}); got {points.shape}")
    return points


def _matrix(m: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} has non-finite entries")
    return m


def _hw(image_hw: tuple[int, int]) -> tuple[int, int]:
    if len(image_hw) != 2 or int(image_hw[0]) <= 0 or int(image_hw[1]) <= 0:
        raise ValueError(f"image_hw must be (H, W) with positive sizes; got {image_hw}")
    return int(image_hw[0]), int(image_hw[1])


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Maps ``points (N, 2)`` by the homography ``h (3, 3)``: ``p' ~ h [x, y, 1]^T``.

    Returns ``(N, 2)`` float64. Points that map to infinity (homogeneous w == 0) come back as
    ``inf``/``nan`` rows; callers drop them with :func:`in_image_mask`.
    """
    h = _matrix(h, (3, 3), "homography")
    points = _points(points, 2)
    hom = points @ h[:, :2].T + h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return hom[:, :2] / hom[:, 2:3]


def rigid_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4x4 matrix ``[[R, t], [0, 1]]`` from ``rotation (3, 3)`` and ``translation (3,)``."""
    rotation = _matrix(rotation, (3, 3), "rotation")
    translation = np.asarray(translation, dtype=np.float64).reshape(-1)
    if translation.shape != (3,):
        raise ValueError(f"translation must have 3 entries; got shape {translation.shape}")
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def _as_rigid(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape == (3, 4):
        t = np.vstack([t, [0.0, 0.0, 0.0, 1.0]])
    return _matrix(t, (4, 4), name)


def invert_rigid(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform ``(4, 4)`` or ``(3, 4)``: ``[[R^T, -R^T t], [0, 1]]``.

    Uses the closed form rather than a general inverse, which is exact for rotations.
    """
    t = _as_rigid(t, "transform")
    r = t[:3, :3]
    return rigid_transform(r.T, -r.T @ t[:3, 3])


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Applies ``t (4, 4)`` or ``(3, 4)`` (``[R|t]``) to ``points (N, 3)``; returns ``(N, 3)``."""
    t = _as_rigid(t, "transform")
    points = _points(points, 3)
    return points @ t[:3, :3].T + t[:3, 3]


def projection_matrix(k: np.ndarray, cam_from_world: np.ndarray | None = None) -> np.ndarray:
    """``P = K [R|t]`` (3, 4) from intrinsics ``k (3, 3)`` and ``cam_from_world (4,4)/(3,4)``.

    With ``cam_from_world`` omitted the camera is the world frame (``[I|0]``).
    """
    k = _matrix(k, (3, 3), "K")
    rt = np.eye(4) if cam_from_world is None else _as_rigid(cam_from_world, "cam_from_world")
    return k @ rt[:3, :]


def project_points(p: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projects world ``points (N, 3)`` with ``p (3, 4)`` (e.g. ``K [R|t]`` or a KITTI ``P_k``).

    Returns ``(uv (N, 2), depth (N,))`` where ``depth`` is the third homogeneous coordinate
    ``(P q)_z`` (the camera z for ``P = K [R|t]`` with a standard ``K``). ``uv`` is only
    meaningful where ``depth > 0``: select with :func:`positive_depth_mask` before using it.
    """
    p = _matrix(p, (3, 4), "projection matrix")
    points = _points(points, 3)
    hom = points @ p[:, :3].T + p[:, 3]
    depth = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / depth[:, None]
    return uv, depth


def backproject_depth(
    depth: np.ndarray, k: np.ndarray, pixels: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-projects a z-depth map into camera coordinates: ``X = depth * K^-1 [x, y, 1]^T``.

    Args:
      depth: ``(H, W)`` z-depth (distance along the optical axis, not along the ray). Pixels
        that are not finite and positive are skipped.
      k: ``(3, 3)`` intrinsics.
      pixels: optional ``(N, 2)`` integer ``(x, y)`` pixels to use; default all valid pixels.

    Returns:
      ``(pixels (M, 2) float64, points (M, 3) float64)``: the valid pixels (row-major order
      when ``pixels`` is omitted) and their camera-frame 3D points.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W); got {depth.shape}")
    k = _matrix(k, (3, 3), "K")
    h, w = depth.shape
    if pixels is None:
        ys, xs = np.mgrid[0:h, 0:w]
        xs, ys = xs.reshape(-1), ys.reshape(-1)
    else:
        pix = _points(pixels, 2, "pixels")
        if np.any(pix != np.round(pix)):
            raise ValueError("pixels must be integer pixel centres")
        xs, ys = pix[:, 0].astype(np.int64), pix[:, 1].astype(np.int64)
        if np.any((xs < 0) | (xs >= w) | (ys < 0) | (ys >= h)):
            raise ValueError(f"pixels must lie inside the {h}x{w} depth map")
    z = depth[ys, xs]
    keep = np.isfinite(z) & (z > 0)
    xs, ys, z = xs[keep], ys[keep], z[keep]
    pix = np.stack([xs, ys], axis=1).astype(np.float64)
    rays = np.concatenate([pix, np.ones((pix.shape[0], 1))], axis=1) @ np.linalg.inv(k).T
    return pix, rays * z[:, None]


def in_image_mask(uv: np.ndarray, image_hw: tuple[int, int], *, margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: ``margin <= x <= W - 1 - margin`` and the same for y (NaN/inf are False).

    The bounds are the outermost pixel centres, so bilinear sampling at a kept point never
    reads outside the image.
    """
    uv = _points(uv, 2, "uv")
    h, w = _hw(image_hw)
    with np.errstate(invalid="ignore"):
        return (
            (uv[:, 0] >= margin)
            & (uv[:, 0] <= w - 1 - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= h - 1 - margin)
        )


def positive_depth_mask(depth: np.ndarray, *, min_depth: float = 1e-6) -> np.ndarray:
    """``(N,)`` bool: finite depth strictly greater than ``min_depth``."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 1:
        raise ValueError(f"depth must have shape (N,); got {depth.shape}")
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > min_depth)


def zbuffer_visible(
    uv: np.ndarray,
    depth: np.ndarray,
    image_hw: tuple[int, int],
    *,
    radius: int = 2,
    depth_tolerance: float = 0.05,
) -> np.ndarray:
    """Z-buffer occlusion test over a set of projected points.

    Points are rounded to their nearest pixel. A point is kept when no projected point whose
    pixel lies within the disc ``dx^2 + dy^2 <= radius^2`` around its own pixel is nearer than
    ``depth * (1 - depth_tolerance)``: it is the nearest surface there up to a relative
    tolerance, so neighbours on the same surface do not hide each other while a foreground
    object does. The radius should
    cover the gaps between projected samples (sparse lidar needs a few pixels, a dense depth
    map one); points on steep surfaces far away may be dropped too, which is the safe side.

    Args:
      uv: ``(N, 2)`` projected points.
      depth: ``(N,)`` their depths (any quantity increasing with distance, e.g. camera z).
      image_hw: ``(H, W)`` of the image they are projected into.
      radius: neighbourhood radius in pixels; 0 compares only points rounding to one pixel.
      depth_tolerance: relative depth margin, in ``[0, 1)``.

    Returns:
      ``(N,)`` bool, True for visible points. Points outside the image, or with non-finite
      or non-positive depth, are False (they cannot be tested).
    """
    uv = _points(uv, 2, "uv")
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != (uv.shape[0],):
        raise ValueError(f"depth must have shape ({uv.shape[0]},); got {depth.shape}")
    if int(radius) != radius or radius < 0:
        raise ValueError(f"radius must be a non-negative integer; got {radius}")
    if not 0.0 <= depth_tolerance < 1.0:
        raise ValueError(f"depth_tolerance must be in [0, 1); got {depth_tolerance}")
    h, w = _hw(image_hw)
    radius = int(radius)
    # Rounding to the nearest pixel centre, so [-0.5, W - 0.5) maps into the buffer.
    testable = positive_depth_mask(depth) & in_image_mask(uv, (h, w), margin=-0.5 + 1e-9)
    visible = np.zeros(uv.shape[0], bool)
    if not testable.any():
        return visible
    xi = np.clip(np.floor(uv[testable, 0] + 0.5).astype(np.int64), 0, w - 1)
    yi = np.clip(np.floor(uv[testable, 1] + 0.5).astype(np.int64), 0, h - 1)
    d = depth[testable]
    nearest = np.full((h, w), np.inf)
    np.minimum.at(nearest, (yi, xi), d)
    nearest = _min_filter_disc(nearest, radius)
    # float32 buffer rounding is far below any useful tolerance; the tiny slack keeps a point
    # from being hidden by its own rounded depth.
    visible[testable] = nearest[yi, xi] >= d * (1.0 - depth_tolerance) * (1.0 - 1e-6)
    return visible


def _min_filter_disc(buffer: np.ndarray, radius: int) -> np.ndarray:
    """Minimum over the disc ``dx^2 + dy^2 <= radius^2`` around each pixel (inf outside)."""
    if radius == 0:
        return buffer
    # A grey erosion is a min filter with the kernel as its neighbourhood.
    off = np.arange(-radius, radius + 1)
    kernel = (off[:, None] ** 2 + off[None, :] ** 2 <= radius**2).astype(np.uint8)
    return cv2.erode(
        buffer.astype(np.float32), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf
    ).astype(np.float64)


def depth_map_visible(
    uv: np.ndarray,
    depth: np.ndarray,
    depth_map: np.ndarray,
    *,
    radius: int = 1,
    depth_tolerance: float = 0.03,
) -> np.ndarray:
    """Tests projected points against the target view's own depth map.

    A point (rounded to its nearest pixel) is kept when (a) no known depth-map pixel within
    the disc ``dx^2 + dy^2 <= radius^2`` is nearer than ``depth * (1 - depth_tolerance)``
    (nothing in front of it, also just beside it, so points at an occluder's edge go), and
    (b) where the depth map is known at its own pixel, it is not farther than
    ``depth * (1 + depth_tolerance)`` either (a point floating in front of the observed
    surface means inconsistent data). Unknown depth (non-finite or <= 0) tests nothing.

    Args:
      uv: ``(N, 2)`` projected points; depth: ``(N,)`` their z-depths.
      depth_map: ``(H, W)`` z-depth of the target view.

    Returns:
      ``(N,)`` bool; points outside the image or with non-positive depth are False.
    """
    uv = _points(uv, 2, "uv")
    depth = np.asarray(depth, dtype=np.float64)
    depth_map = np.asarray(depth_map, dtype=np.float64)
    if depth.shape != (uv.shape[0],):
        raise ValueError(f"depth must have shape ({uv.shape[0]},); got {depth.shape}")
    if depth_map.ndim != 2:
        raise ValueError(f"depth_map must have shape (H, W); got {depth_map.shape}")
    if int(radius) != radius or radius < 0:
        raise ValueError(f"radius must be a non-negative integer; got {radius}")
    if not 0.0 <= depth_tolerance < 1.0:
        raise ValueError(f"depth_tolerance must be in [0, 1); got {depth_tolerance}")
    h, w = depth_map.shape
    known = np.isfinite(depth_map) & (depth_map > 0)
    buffer = np.where(known, depth_map, np.inf)
    ok = positive_depth_mask(depth) & in_image_mask(uv, (h, w), margin=-0.5 + 1e-9)
    out = np.zeros(uv.shape[0], bool)
    xi = np.clip(np.floor(uv[ok, 0] + 0.5).astype(np.int64), 0, w - 1)
    yi = np.clip(np.floor(uv[ok, 1] + 0.5).astype(np.int64), 0, h - 1)
    d = depth[ok]
    nothing_in_front = _min_filter_disc(buffer, int(radius))[yi, xi] >= d * (1.0 - depth_tolerance)
    own = buffer[yi, xi]
    not_floating = ~np.isfinite(own) | (own <= d * (1.0 + depth_tolerance))
    out[ok] = nothing_in_front & not_floating
    return out


def scale_points(
    points: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> np.ndarray:
    """Maps ``points (N, 2)`` from an ``from_hw`` image to the same scene point in ``to_hw``.

    With pixel centres at integers, pixel edges sit at -0.5 and W - 0.5, so resizing maps
    ``x' = (x + 0.5) * W' / W - 0.5`` (and the same for y). This is the mapping
    ``cv2.resize`` samples with. Offsets between points (disparities, flow) scale by
    ``W' / W`` alone.
    """
    points = _points(points, 2)
    h0, w0 = _hw(from_hw)
    h1, w1 = _hw(to_hw)
    sx, sy = w1 / w0, h1 / h0
    return np.stack([(points[:, 0] + 0.5) * sx - 0.5, (points[:, 1] + 0.5) * sy - 0.5], axis=1)


def disparity_correspondences(
    disparity: np.ndarray,
    *,
    target_width: int | None = None,
    occlusion_radius: int | None = 1,
    depth_tolerance: float = 0.03,
    disparity_offset: float = 0.0,
) -> np.ndarray:
    """Correspondences of a rectified stereo pair from the first (left) image's disparity.

    Every valid pixel ``(x, y)`` matches ``(x - d, y)`` in the second image. Invalid
    disparities (non-finite or ``<= 0``; KITTI marks them 0, Middlebury inf) are dropped, as
    are matches that leave the second image.

    Args:
      disparity: ``(H, W)`` disparity of the first image in pixels.
      target_width: the second image's width (default ``W``).
      occlusion_radius: when not None, drops first-image pixels hidden in the second image by
        a nearer pixel landing close by (:func:`zbuffer_visible`, with depth ``1 / (d +
        disparity_offset)``, which is proportional to true depth for rectified stereo).
        Occluded-but-labelled pixels exist in e.g. KITTI ``disp_occ`` and Middlebury GT.
      depth_tolerance: relative depth tolerance of that test.
      disparity_offset: Middlebury's ``doffs`` (added to ``d`` before taking depth); 0 else.

    Returns:
      ``(M, 4)`` float64 rows ``(x, y, x - d, y)``, row-major over pixels.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must have shape (H, W); got {disparity.shape}")
    h, w = disparity.shape
    w2 = w if target_width is None else int(target_width)
    ys, xs = np.nonzero(np.isfinite(disparity) & (disparity > 0))
    d = disparity[ys, xs]
    c1 = np.stack([xs, ys], axis=1).astype(np.float64)
    c2 = np.stack([xs - d, ys], axis=1)
    keep = in_image_mask(c2, (h, w2))
    c1, c2, d = c1[keep], c2[keep], d[keep]
    if occlusion_radius is not None and c1.shape[0]:
        with np.errstate(divide="ignore"):
            pseudo_depth = 1.0 / (d + disparity_offset)
        keep = zbuffer_visible(
            c2, pseudo_depth, (h, w2), radius=occlusion_radius, depth_tolerance=depth_tolerance
        )
        c1, c2 = c1[keep], c2[keep]
    return np.concatenate([c1, c2], axis=1)


def flow_correspondences(
    flow: np.ndarray, valid: np.ndarray | None = None, *, target_hw: tuple[int, int] | None = None
) -> np.ndarray:
    """Correspondences from a forward optical flow map: ``c2 = c1 + flow(c1)``.

    Args:
      flow: ``(H, W, 2)`` flow ``(u, v)`` in pixels of the first image.
      valid: optional ``(H, W)`` bool; pixels with non-finite flow are invalid regardless.
      target_hw: the second image's size (default ``(H, W)``); matches leaving it are dropped.

    Returns:
      ``(M, 4)`` float64 rows ``(x, y, x + u, y + v)``, row-major over pixels.
    """
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2); got {flow.shape}")
    h, w = flow.shape[:2]
    ok = np.all(np.isfinite(flow), axis=2)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != (h, w):
            raise ValueError(f"valid must have shape {(h, w)}; got {valid.shape}")
        ok &= valid.astype(bool)
    ys, xs = np.nonzero(ok)
    c1 = np.stack([xs, ys], axis=1).astype(np.float64)
    c2 = c1 + flow[ys, xs]
    keep = in_image_mask(c2, (h, w) if target_hw is None else target_hw)
    return np.concatenate([c1[keep], c2[keep]], axis=1)
