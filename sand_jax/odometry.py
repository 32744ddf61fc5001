"""Frame-to-frame stereo visual odometry with any descriptor (paper section 5.4, as a VO front end).

The paper drops SAND descriptors into S-PTAM in place of ORB. This module is the part of such a
system that the descriptor changes: a stereo VO front end, everything but the descriptor shared,
so methods compare on equal terms. It is visual odometry, not S-PTAM: no map, no bundle
adjustment over keyframes, no loop closure.

Per frame ``t`` (rectified left / right images):

1. keypoints in both images (:func:`sand_jax.matching.detect_orb`, ORB's oriented FAST, or
   :func:`~sand_jax.matching.detect_gftt`), spread over a grid (:func:`~sand_jax.matching.bucket`);
2. the method's descriptors there (:class:`Describer`: ORB, SIFT from :mod:`sand_jax.evaluation.baselines`,
   or a dense model through :class:`DenseDescriber`);
3. stereo matches left -> right inside the epipolar band (``|dy| <= stereo_band``, disparity in
   ``[min_disparity, max_disparity]``) with the matcher of ``config.stereo_mode``, triangulated in
   the left camera (:func:`triangulate`);
4. temporal matches of frame ``t - 1``'s triangulated points to frame ``t``'s left keypoints, and
   ``cv2.solvePnPRansac`` (EPnP hypotheses, OpenCV RNG seeded per frame) followed by
   ``cv2.solvePnPRefineLM`` on the inliers: the motion ``t - 1 -> t``;
5. with ``window > 1``, the local refinement: frames ``t - window .. t - 2`` are matched to ``t``
   as well, their points carried into frame ``t - 1`` by the poses already estimated, and the
   pose re-refined by Levenberg-Marquardt over the inliers of every frame of the window.

A frame whose PnP finds fewer than ``min_inliers`` inliers is *not tracked*: its motion is the
previous one (a constant-velocity guess), and it is counted in :attr:`Trajectory.tracked`.
Poses are those of the left camera, ``(4, 4)`` maps from its frame ``t`` coordinates to those of
frame 0 (x right, y down, z forward: OpenCV's and KITTI's camera convention).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from typing import Any, Literal, NamedTuple, Protocol

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import matching
from sand_jax._api import sample
from sand_jax.evaluation.baselines import to_gray_uint8

__all__ = [
    "BASELINE_RANGE_M",
    "DenseDescriber",
    "Describer",
    "MAX_KEYPOINTS",
    "MAX_WINDOW",
    "StereoRig",
    "Trajectory",
    "VOConfig",
    "KITTI_LENGTHS",
    "change_frame",
    "check_poses",
    "kitti_errors",
    "run",
    "triangulate",
]

# Bounds of the resource-sized settings (VOConfig refuses more): the matchers pad every frame's
# keypoints to max_keypoints rows, and the window matches each frame to `window` earlier ones.
MAX_KEYPOINTS = 20000
MAX_WINDOW = 20
# A stereo rig's plausible baseline, metres: phones' rigs are about 1 cm apart, KITTI's 0.54 m,
# wide surveying rigs a few metres. Outside it the calibration is in other units (mm, px) or
# corrupt, and every distance computed from it would be off by that factor.
BASELINE_RANGE_M = (1e-3, 10.0)
# |R^T R - I| of a rigid pose: poses printed with 6-7 significant digits are within ~1e-6.
RIGID_TOLERANCE = 1e-4


class Describer(Protocol):
    """What the pipeline needs of a descriptor: :class:`sand_jax.evaluation.baselines.ORB` and
    :class:`~sand_jax.evaluation.baselines.SIFT` are describers, and so is :class:`DenseDescriber`."""

    name: str
    binary: bool

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(values (M, D), valid (M,))``."""
        ...


@dataclasses.dataclass(frozen=True)
class DenseDescriber:
    """A dense model as a describer: ``dense(image) -> (H, W, D)``, sampled bilinearly at the
    keypoints (no aggregation over a patch, as in the paper).

    Attributes:
      dense: e.g. ``functools.partial(sand_jax.features, variables)`` or
        :meth:`sand_jax.models.Model.dense` of a loaded model.
      name: the method's label.
    """

    dense: Callable[[np.ndarray], Any]
    name: str = "SAND"
    binary: bool = dataclasses.field(default=False, init=False)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W[, 3])``, ``points (M, 2)`` -> ``(float32 (M, D), valid (M,))``."""
        points = np.asarray(points, np.float32)
        if points.ndim != 2 or points.shape[1] != 2:
            raise ValueError(f"DenseDescriber.describe: points must be (M, 2), got shape {points.shape}")
        dense = jnp.asarray(self.dense(image))
        m = points.shape[0]
        # Padded to a fixed size bucket so that the sampler compiles once per bucket, not per count.
        size = max(64, 1 << max(m - 1, 1).bit_length())
        padded = np.zeros((size, 2), np.float32)
        padded[:m] = points
        values = np.asarray(_sample_jit(dense, jnp.asarray(padded)))[:m]
        return values.astype(np.float32), np.ones((m,), bool)


_sample_jit = jax.jit(sample)


@dataclasses.dataclass(frozen=True, eq=False)
class StereoRig:
    """A rectified stereo pair (checked on construction: finite, plausible, rigid).

    Attributes:
      K: ``(3, 3)`` intrinsics of both (rectified) cameras: ``fx, fy > 0``, last row
        ``(0, 0, 1)``.
      baseline: metres; the right camera sits at ``+baseline`` along the left camera's x axis,
        within :data:`BASELINE_RANGE_M`.
      left_from_reference: ``(4, 4)`` rigid map from a reference camera's coordinates into the
        left camera's (for KITTI: cam0 -> the left camera used), to compare with poses given
        in the reference frame (:func:`change_frame`).

    Raises:
      ValueError: one line naming the attribute that is non-finite, of the wrong shape, or
        implausible.
    """

    K: np.ndarray
    baseline: float
    left_from_reference: np.ndarray

    def __post_init__(self):
        k = np.array(self.K, np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"StereoRig: K must be (3, 3), got shape {k.shape}")
        if not np.all(np.isfinite(k)):
            raise ValueError(f"StereoRig: K must be finite, got {k.tolist()}")
        if not (k[0, 0] > 0 and k[1, 1] > 0) or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] or k[2, :2].any():
            raise ValueError(f"StereoRig: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                             f"got {k.tolist()}")
        try:
            baseline = float(self.baseline)
        except (TypeError, ValueError):
            raise ValueError(f"StereoRig: baseline must be a number of metres, got {self.baseline!r}") from None
        lo, hi = BASELINE_RANGE_M
        if not lo <= baseline <= hi:  # NaN fails too
            raise ValueError(
                f"StereoRig: baseline {baseline:.4g} m is outside the plausible {lo:g}..{hi:g} m "
                "(a calibration in other units, e.g. mm or px, or a right camera left of the left one)"
            )
        ref = np.array(self.left_from_reference, np.float64)
        if ref.shape != (4, 4):
            raise ValueError(f"StereoRig: left_from_reference must be (4, 4), got shape {ref.shape}")
        problem = _rigid_problem(ref)
        if problem:
            raise ValueError(f"StereoRig: left_from_reference {problem}")
        k.setflags(write=False)
        ref.setflags(write=False)
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "baseline", baseline)
        object.__setattr__(self, "left_from_reference", ref)

    @classmethod
    def from_projections(cls, p_left: np.ndarray, p_right: np.ndarray) -> StereoRig:
        """From KITTI-style rectified projections ``P_k = K [I | t_k]`` acting on a reference
        camera's coordinates (``calib.txt``'s P0..P3 act on cam0's).

        Raises:
          ValueError: projections that are not ``(3, 4)``, not finite, not a rectified pair, or
            give an implausible rig (see the class).
        """
        p_left, p_right = np.asarray(p_left, np.float64), np.asarray(p_right, np.float64)
        if p_left.shape != (3, 4) or p_right.shape != (3, 4):
            raise ValueError(f"StereoRig: projections must be (3, 4), got {p_left.shape} and {p_right.shape}")
        if not (np.all(np.isfinite(p_left)) and np.all(np.isfinite(p_right))):
            raise ValueError("StereoRig: the projections must be finite")
        k = p_left[:, :3]
        if not np.allclose(p_right[:, :3], k, rtol=1e-6, atol=1e-6):
            raise ValueError("StereoRig: the two projections have different intrinsics (not a rectified pair)")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and np.allclose(k[2], [0.0, 0.0, 1.0])):
            raise ValueError(f"StereoRig: the projections' K must be upper triangular with fx, fy > 0 and "
                             "last row (0, 0, 1), "
                             f"got {k.tolist()}")
        t_left = np.linalg.solve(k, p_left[:, 3])
        t_right = np.linalg.solve(k, p_right[:, 3])
        baseline = float(t_left[0] - t_right[0])
        if baseline <= 0:
            raise ValueError(
                f"StereoRig: the right camera is not to the right of the left one (baseline {baseline:.4g} m)"
            )
        left_from_ref = np.eye(4)
        left_from_ref[:3, 3] = t_left
        return cls(k.copy(), baseline, left_from_ref)


def _rigid_problem(m: np.ndarray) -> str | None:
    """What makes ``m (4, 4)`` not a rigid transform (None when it is one)."""
    if not np.all(np.isfinite(m)):
        return "is not finite"
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_TOLERANCE):
        return f"has bottom row {m[3].tolist()}, not (0, 0, 0, 1)"
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > RIGID_TOLERANCE:
        return f"is not rigid: its rotation is scaled or sheared (|R^T R - I| = {err:.3g})"
    if np.linalg.det(r) <= 0:
        return "is not rigid: its rotation is a reflection (det R < 0)"
    return None


def check_poses(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    """``poses`` as float64 ``(N, 4, 4)`` rigid transforms, or a ValueError naming ``name`` and the
    first bad pose (non-finite, bottom row not ``(0, 0, 0, 1)``, rotation scaled, sheared or
    reflected beyond :data:`RIGID_TOLERANCE`)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name} must be (N, 4, 4) with N >= 1, got shape {poses.shape}")
    finite = np.all(np.isfinite(poses), axis=(1, 2))
    if not finite.all():
        raise ValueError(f"{name}[{int(np.argmin(finite))}] is not finite")
    r = poses[:, :3, :3]
    err = np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(poses[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = (err > RIGID_TOLERANCE) | (bottom > RIGID_TOLERANCE) | (np.linalg.det(r) <= 0)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{name}[{i}] {_rigid_problem(poses[i])}")
    return poses


def change_frame(poses: np.ndarray, a_from_b: np.ndarray) -> np.ndarray:
    """Poses of camera ``a`` ``(N, 4, 4)`` (``a_t -> a_0``) as poses of a camera ``b`` rigidly
    attached to it: ``b_t -> b_0 = inv(a_from_b) @ pose @ a_from_b``."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"change_frame: poses must be (N, 4, 4), got {poses.shape}")
    a_from_b = np.asarray(a_from_b, np.float64)
    return np.linalg.inv(a_from_b)[None] @ poses @ a_from_b[None]


def triangulate(
    left: np.ndarray, right: np.ndarray, K: np.ndarray, baseline: float
) -> np.ndarray:
    """Points of a rectified pair in the left camera: ``z = fx b / d``, ``d = x_l - x_r``,
    ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy`` (``v`` the mean of the two rows).

    Args:
      left, right: ``(M, 2)`` matched pixel positions ``(x, y)``.
      K: ``(3, 3)`` intrinsics.
      baseline: metres.

    Returns:
      ``(M, 3)`` float64; non-finite where ``d <= 0``.
    """
    left, right = np.asarray(left, np.float64), np.asarray(right, np.float64)
    if left.ndim != 2 or left.shape[1] != 2 or left.shape != right.shape:
        raise ValueError(f"triangulate: left and right must be matching (M, 2), got {left.shape} and {right.shape}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = left[:, 0] - right[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d > 0, fx * baseline / d, np.nan)
    v = 0.5 * (left[:, 1] + right[:, 1])
    return np.stack([(left[:, 0] - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


@dataclasses.dataclass(frozen=True)
class VOConfig:
    """Settings of :func:`run` (shared by every method of a comparison).

    Attributes:
      detector: ``'orb'`` (oriented FAST, the paper's) or ``'gftt'`` (Shi-Tomasi).
      max_keypoints: keypoints per image after bucketing, 8 .. :data:`MAX_KEYPOINTS`.
      grid: ``(rows, cols)`` of the bucketing grid.
      stereo_mode, stereo_th: matcher and ratio threshold of left-right matching.
      stereo_band: largest row difference of a stereo match, pixels.
      min_disparity, max_disparity: disparity range, pixels (None: a third of the width).
      temporal_mode, temporal_th: matcher and ratio threshold of frame-to-frame matching.
      temporal_radius: largest image motion of a point between frames (None: no limit).
      ransac_threshold: PnP inlier threshold, pixels.
      ransac_iterations, ransac_confidence: ``cv2.solvePnPRansac`` settings.
      min_inliers: fewer PnP inliers and the frame is not tracked.
      window: frames of the local refinement (1: frame to frame only), at most
        :data:`MAX_WINDOW`.
      subpixel: refine keypoint positions with ``cv2.cornerSubPix`` (for every method alike;
        descriptors are still computed where each method computes them). Off by default: on
        the 40-frame synthetic sequence it halved ORB's APE but raised SIFT's by 40 %.
      seed: OpenCV's RNG seed (``cv2.setRNGSeed(seed + t)`` before frame ``t``'s RANSAC).
    """

    detector: Literal["orb", "gftt"] = "orb"
    max_keypoints: int = 1000
    grid: tuple[int, int] = (4, 8)
    stereo_mode: matching.Mode = "smnn"
    stereo_th: float = 0.95
    stereo_band: float = 1.5
    min_disparity: float = 0.5
    max_disparity: float | None = None
    temporal_mode: matching.Mode = "smnn"
    temporal_th: float = 0.95
    temporal_radius: float | None = None
    ransac_threshold: float = 2.0
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    min_inliers: int = 12
    window: int = 1
    subpixel: bool = False
    seed: int = 0

    def __post_init__(self):
        if self.detector not in ("orb", "gftt"):
            raise ValueError(f"VOConfig: detector must be 'orb' or 'gftt', got {self.detector!r}")
        for name in ("stereo_mode", "temporal_mode"):
            if getattr(self, name) not in matching._MODES:
                raise ValueError(f"VOConfig: {name} must be one of {matching._MODES}, got {getattr(self, name)!r}")
        for name, lo, hi in (("max_keypoints", 8, MAX_KEYPOINTS), ("min_inliers", 4, None),
                             ("window", 1, MAX_WINDOW), ("ransac_iterations", 1, None)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
                bound = f"an integer {lo}..{hi}" if hi is not None else f"an integer >= {lo}"
                raise ValueError(f"VOConfig: {name} must be {bound}, got {v!r}")
        if len(self.grid) != 2 or any(isinstance(g, bool) or not isinstance(g, (int, np.integer)) or g < 1
                                      for g in self.grid):
            raise ValueError(f"VOConfig: grid must be two integers >= 1, got {self.grid}")
        for name in ("stereo_th", "temporal_th", "stereo_band", "min_disparity", "ransac_threshold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"VOConfig: {name} must be a finite number >= 0, got {v!r}")
        if not self.ransac_threshold > 0:
            raise ValueError(f"VOConfig: ransac_threshold must be > 0, got {self.ransac_threshold!r}")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError(f"VOConfig: ransac_confidence must be in (0, 1), got {self.ransac_confidence!r}")
        for name in ("max_disparity", "temporal_radius"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"VOConfig: {name} must be None or a finite number > 0, got {v!r}")
        if self.max_disparity is not None and self.max_disparity <= self.min_disparity:
            raise ValueError(f"VOConfig: max_disparity {self.max_disparity} must exceed min_disparity "
                             f"{self.min_disparity}")


class Trajectory(NamedTuple):
    """The result of :func:`run`.

    Attributes:
      poses: ``(N, 4, 4)`` left camera ``t -> 0``.
      tracked: ``(N,)`` bool: frame 0, and frames whose PnP succeeded.
      inliers: ``(N,)`` PnP inliers (0 for frame 0 and lost frames).
      stereo_points: ``(N,)`` triangulated stereo matches per frame.
      timings: seconds over the sequence: ``detect``, ``describe`` (the descriptor, including a
        dense model's forward pass), ``match`` (stereo and temporal), ``pose`` (PnP, refinement)
        and ``total``.
    """

    poses: np.ndarray
    tracked: np.ndarray
    inliers: np.ndarray
    stereo_points: np.ndarray
    timings: dict[str, float]


class _Frame(NamedTuple):
    points: np.ndarray  # (K, 2) left keypoints
    desc: np.ndarray  # (K, D) their descriptors
    xyz: np.ndarray  # (S, 3) triangulated points in this frame's left camera
    xyz_desc: np.ndarray  # (S, D) their descriptors
    xyz_points: np.ndarray  # (S, 2) their left keypoints


def _refine_subpixel(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``cv2.cornerSubPix`` on a 7x7 window; a point that moves more than a pixel (no corner
    there) keeps its detected position. Integer FAST positions would quantise disparities."""
    if len(points) == 0:
        return points
    gray = _gray(image)
    refined = cv2.cornerSubPix(
        gray, points.reshape(-1, 1, 2).astype(np.float32).copy(), (3, 3), (-1, -1),
        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.01),
    ).reshape(-1, 2)
    moved = np.linalg.norm(refined - points, axis=1) > 1.0
    return np.where(moved[:, None], points, refined).astype(np.float32)


def _gray(image: np.ndarray) -> np.ndarray:
    return to_gray_uint8(np.asarray(image))


def _detect(image: np.ndarray, config: VOConfig) -> np.ndarray:
    hw = np.asarray(image).shape[:2]
    # Detect more than needed, then keep the strongest per cell for spread.
    if config.detector == "orb":
        kps = matching.detect_orb(image, max_keypoints=3 * config.max_keypoints)
    else:
        kps = matching.detect_gftt(image, max_keypoints=3 * config.max_keypoints, min_distance=3.0)
    cells = config.grid[0] * config.grid[1]
    kps = matching.bucket(kps, hw, grid=config.grid, per_cell=max(1, -(-config.max_keypoints // cells)))
    points = matching.keypoint_array(kps[: config.max_keypoints])
    return _refine_subpixel(image, points) if config.subpixel else points


def _describe(describer: Describer, image, points) -> tuple[np.ndarray, np.ndarray]:
    values, valid = describer.describe(image, points)
    values, valid = np.asarray(values), np.asarray(valid, bool)
    return points[valid], values[valid]


def _match(desc1, desc2, *, mode, th, binary, size, points1=None, points2=None, window=None):
    """Indices ``(M, 2)`` of the matches; both sets padded to ``size`` rows (masked), so that
    every frame reuses one compiled matcher per mode."""
    n1, n2 = len(desc1), len(desc2)
    size = max(size, n1, n2)
    pad = lambda x: np.concatenate([x, np.zeros((size - len(x),) + x.shape[1:], x.dtype)])  # noqa: E731
    mask = lambda n: np.arange(size) < n  # noqa: E731
    p1 = None if points1 is None else pad(np.asarray(points1, np.float32))
    p2 = None if points2 is None else pad(np.asarray(points2, np.float32))
    _, idx, valid = matching.match_masked(
        pad(desc1), pad(desc2), mode=mode, th=th, binary=binary, mask1=mask(n1), mask2=mask(n2),
        points1=p1, points2=p2, window=window,
    )
    idx, valid = np.asarray(idx, np.int64)[:n1], np.asarray(valid)[:n1]
    return idx[valid]


def _pnp(object_points, image_points, K, config: VOConfig):
    """``cv2.solvePnPRansac`` then LM on the inliers: ``(T (4, 4) camera <- object frame, inliers)``."""
    if len(object_points) < max(config.min_inliers, 6):
        return None, np.zeros((0,), np.int64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        object_points.astype(np.float64), image_points.astype(np.float64), K, None,
        iterationsCount=config.ransac_iterations, reprojectionError=config.ransac_threshold,
        confidence=config.ransac_confidence, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < config.min_inliers:
        return None, np.zeros((0,), np.int64)
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(
        object_points[inl].astype(np.float64), image_points[inl].astype(np.float64), K, None, rvec, tvec
    )
    return _to_matrix(rvec, tvec), inl


def _to_matrix(rvec, tvec) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    t[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return t


def _reprojection_inliers(T, object_points, image_points, K, threshold):
    cam = object_points @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    err = np.linalg.norm(uv - image_points, axis=1)
    return np.flatnonzero((cam[:, 2] > 0) & (err <= threshold))


def _check_frame(t: int, side: str, image: Any) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)) or min(image.shape[:2]) < 1:
        raise ValueError(f"run: frame {t}: {side} image must be (H, W) or (H, W, 1|3), got shape {image.shape}")
    if image.dtype == np.uint8:
        return image
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"run: frame {t}: {side} image must be uint8 or float in [0, 1], got {image.dtype}")
    if not np.all(np.isfinite(image)):
        raise ValueError(f"run: frame {t}: {side} image has non-finite pixels")
    lo, hi = float(image.min()), float(image.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"run: frame {t}: {side} float image must lie in [0, 1], got {lo:.4g}..{hi:.4g}")
    return image


def run(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    rig: StereoRig,
    describer: Describer,
    config: VOConfig = VOConfig(),
) -> Trajectory:
    """Stereo VO over a sequence of rectified pairs (see the module docstring).

    Args:
      frames: ``(left (H, W[, 3]), right (H, W[, 3]))`` per frame, uint8 or float in [0, 1];
        every image of the sequence the same size.
      rig: the stereo rig.
      describer: the descriptor (:class:`Describer`).
      config: :class:`VOConfig`.

    Returns:
      :class:`Trajectory` of the left camera.

    Raises:
      ValueError: (one line naming the frame) left and right of different sizes, a frame of
        another size than frame 0, an image that is not uint8 or finite float in [0, 1].
    """
    K = np.asarray(rig.K, np.float64)
    timings = dict(detect=0.0, describe=0.0, match=0.0, pose=0.0, total=0.0)
    poses: list[np.ndarray] = []
    tracked, inliers, stereo_count = [], [], []
    history: list[_Frame] = []  # the last `window` frames
    motion = np.eye(4)  # last motion t-1 -> t as camera_t <- camera_{t-1}
    start_all = time.perf_counter()
    size = None
    for t, (left, right) in enumerate(frames):
        left, right = _check_frame(t, "left", left), _check_frame(t, "right", right)
        if left.shape[:2] != right.shape[:2]:
            raise ValueError(f"run: frame {t}: left {left.shape} and right {right.shape} differ in size")
        if size is None:
            size = left.shape[:2]
        elif left.shape[:2] != size:
            raise ValueError(f"run: frame {t} is {left.shape[0]}x{left.shape[1]} but frame 0 is "
                             f"{size[0]}x{size[1]}: every frame of a sequence must have one size")
        h, w = left.shape[:2]
        s = time.perf_counter()
        pl, pr = _detect(left, config), _detect(right, config)
        timings["detect"] += time.perf_counter() - s
        s = time.perf_counter()
        pl, dl = _describe(describer, left, pl)
        pr, dr = _describe(describer, right, pr)
        timings["describe"] += time.perf_counter() - s

        s = time.perf_counter()
        d_max = config.max_disparity if config.max_disparity is not None else w / 3.0
        band = matching.Window(-d_max, -config.min_disparity, -config.stereo_band, config.stereo_band)
        sidx = (
            _match(dl, dr, mode=config.stereo_mode, th=config.stereo_th, binary=describer.binary,
                   size=config.max_keypoints, points1=pl, points2=pr, window=band)
            if len(pl) and len(pr) else np.zeros((0, 2), np.int64)
        )
        xyz = triangulate(pl[sidx[:, 0]], pr[sidx[:, 1]], K, rig.baseline)
        good = np.all(np.isfinite(xyz), axis=1)
        frame = _Frame(pl, dl, xyz[good], dl[sidx[good, 0]], pl[sidx[good, 0]])
        stereo_count.append(int(good.sum()))

        if t == 0:
            timings["match"] += time.perf_counter() - s
            poses.append(np.eye(4))
            tracked.append(True)
            inliers.append(0)
            history.append(frame)
            continue
        prev = history[-1]
        radius = config.temporal_radius
        win = None if radius is None else matching.Window(-radius, radius, -radius, radius)
        tidx = (
            _match(prev.xyz_desc, dl, mode=config.temporal_mode, th=config.temporal_th,
                   binary=describer.binary, size=config.max_keypoints, points1=prev.xyz_points,
                   points2=pl, window=win)
            if len(prev.xyz) and len(pl) else np.zeros((0, 2), np.int64)
        )
        # Older frames of the window, matched to this frame the same way.
        older = []
        for back, old in enumerate(reversed(history[:-1]), start=2):
            if len(old.xyz) == 0 or len(pl) == 0:
                continue
            win_b = None if radius is None else matching.Window(
                -back * radius, back * radius, -back * radius, back * radius)
            older.append((back, old, _match(
                old.xyz_desc, dl, mode=config.temporal_mode, th=config.temporal_th,
                binary=describer.binary, size=config.max_keypoints, points1=old.xyz_points,
                points2=pl, window=win_b)))
        timings["match"] += time.perf_counter() - s

        s = time.perf_counter()
        cv2.setRNGSeed(int(config.seed) + t)
        T, inl = _pnp(prev.xyz[tidx[:, 0]], pl[tidx[:, 1]], K, config)
        if T is not None and older:
            # Local refinement: points of older frames carried into frame t-1 by the estimated
            # poses, pooled with t-1's inliers under the current estimate, LM over all of them.
            obj = [prev.xyz[tidx[:, 0]]]
            img = [pl[tidx[:, 1]]]
            for back, old, idx in older:
                prev_from_old = np.linalg.inv(poses[-1]) @ poses[-back]
                obj.append(old.xyz[idx[:, 0]] @ prev_from_old[:3, :3].T + prev_from_old[:3, 3])
                img.append(pl[idx[:, 1]])
            obj_all, img_all = np.concatenate(obj), np.concatenate(img)
            keep = _reprojection_inliers(T, obj_all, img_all, K, config.ransac_threshold)
            if len(keep) >= config.min_inliers:
                rvec, tvec = cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].copy()
                rvec, tvec = cv2.solvePnPRefineLM(obj_all[keep], img_all[keep], K, None, rvec, tvec)
                T = _to_matrix(rvec, tvec)
        timings["pose"] += time.perf_counter() - s
        if T is None:
            T = motion  # constant velocity through a lost frame
            tracked.append(False)
            inliers.append(0)
        else:
            motion = T
            tracked.append(True)
            inliers.append(int(len(inl)))
        poses.append(poses[-1] @ np.linalg.inv(T))
        history.append(frame)
        del history[: -config.window]
    timings["total"] = time.perf_counter() - start_all
    if not poses:
        raise ValueError("run: the sequence has no frames")
    return Trajectory(
        np.stack(poses), np.array(tracked, bool), np.array(inliers, np.int64),
        np.array(stereo_count, np.int64), timings,
    )


# -------------------------------------------------------------------------------- metrics

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def kitti_errors(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    *,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = 10,
) -> dict[str, float] | None:
    """KITTI odometry errors, as the devkit's ``evaluate_odometry.cpp`` defines them.

    From every ``step``-th frame ``i`` and for each length ``L``, the segment ends at the first
    frame ``j`` whose ground-truth path length from ``i`` exceeds ``L``;
    ``E = inv(inv(est_i) est_j) inv(gt_i) gt_j`` is its error, with translational error
    ``||t(E)|| / L`` and rotational error ``acos(clip((trace(R(E)) - 1) / 2, -1, 1)) / L``. The
    results are the means over all segments of all lengths.

    Args:
      gt_poses, est_poses: ``(N, 4, 4)`` camera ``t -> 0`` poses (KITTI's poses files).
      lengths: segment lengths in metres (the devkit's 100..800 by default).
      step: first frames of segments, every ``step`` frames (the devkit's 10).

    Returns:
      ``{'t_err_pct', 'r_err_deg_per_100m', 'segments'}`` (``t`` in % of the length, ``r`` in
      degrees per 100 m), or None when no segment fits in the sequence.

    Raises:
      ValueError: poses of other shapes, or not finite and rigid (:func:`check_poses`: no
        segment is silently dropped, no NaN returned); lengths that are not finite and
        positive; ``step < 1``.
    """
    gt, est = np.asarray(gt_poses, np.float64), np.asarray(est_poses, np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or gt.shape != est.shape:
        raise ValueError(f"kitti_errors: poses must be two (N, 4, 4) of the same N, got {gt.shape} and {est.shape}")
    gt = check_poses(gt, "kitti_errors: gt_poses")
    est = check_poses(est, "kitti_errors: est_poses")
    try:
        lengths = tuple(float(v) for v in lengths)
    except (TypeError, ValueError):
        raise ValueError(f"kitti_errors: lengths must be numbers of metres, got {lengths!r}") from None
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"kitti_errors: step must be an integer >= 1, got {step!r}")
    if not lengths or not all(np.isfinite(v) and v > 0 for v in lengths):
        raise ValueError(f"kitti_errors: lengths must be finite and positive, got {lengths}")
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for length in lengths:
            beyond = np.flatnonzero(dist > dist[first] + length)
            if beyond.size == 0:
                continue
            last = int(beyond[0])
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            error = np.linalg.inv(delta_est) @ delta_gt
            cos = 0.5 * (np.trace(error[:3, :3]) - 1.0)
            r_errs.append(np.arccos(np.clip(cos, -1.0, 1.0)) / length)
            t_errs.append(np.linalg.norm(error[:3, 3]) / length)
    if not t_errs:
        return None
    return {
        "t_err_pct": float(100.0 * np.mean(t_errs)),
        "r_err_deg_per_100m": float(np.degrees(np.mean(r_errs)) * 100.0),
        "segments": len(t_errs),
    }
