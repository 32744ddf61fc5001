"""Camera-pose data in the Cambridge Landmarks layout (Kendall et al., ICCV 2015), for PoseNet.

A scene folder holds ``dataset_train.txt`` and ``dataset_test.txt``: up to three header lines
(recognised as lines that are not pose rows, so a file without them loses no image), then
one image per line, ``image_path x y z qw qx qy qz``, the path relative to the scene folder,
``(x, y, z)`` the camera centre in the world and ``q`` the camera-from-world rotation as a
quaternion ``(w, x, y, z)`` (VisualSFM's convention, which the dataset was made with).

- :func:`read_split`: one split, checked line by line (one-line :class:`DataError` naming the
  file and line for a missing image, a bad field count, a non-finite number, a position beyond
  :data:`MAX_COORDINATE`, a zero or far-from-unit quaternion; near-unit ones are normalised);
- :func:`render_scene`: a rendered scene with exact poses: one fixed random layout of
  :mod:`sand_jax.data.scenes`, cameras drawn along a path through it, a train and a test split;
- :func:`write_scene`: writes such a scene in the layout (so PoseNet runs out of the box);
- :func:`rotation_to_quaternion`, :func:`quaternion_to_rotation`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from sand_jax.data import formats, raycast, scenes
from sand_jax.data.record import DataError

SPLITS = ("train", "test")
HEADER = ("Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", "")
# Cambridge's quaternions are printed with 6-7 significant digits; a norm further than this
# from 1 is not rounding but a wrong column or a corrupt file.
QUATERNION_TOLERANCE = 1e-2
# Camera centres further than this from the origin (metres) are refused: Cambridge's scenes
# span hundreds of metres, and float32 training overflows long before 1e300.
MAX_COORDINATE = 1e6


class PoseSplit(NamedTuple):
    """Images with their camera poses.

    Attributes:
      names: ``N`` image paths relative to the scene folder.
      images: ``(N, H, W, 3)`` uint8.
      positions: ``(N, 3)`` float64 camera centres.
      quaternions: ``(N, 4)`` float64 unit camera-from-world rotations ``(w, x, y, z)``.
    """

    names: tuple[str, ...]
    images: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray


# ------------------------------------------------------------------------------ rotations


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation -> unit quaternion ``(4,)`` ``(w, x, y, z)`` with ``w >= 0``
    (Shepperd's method: the largest of the four squared components is taken from the diagonal,
    the others from off-diagonal sums, so no division is by a small number)."""
    r = np.asarray(r, np.float64)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"not a (3, 3) rotation matrix: {np.array2string(r, precision=4)}")
    t = np.trace(r)
    i = int(np.argmax([t, r[0, 0], r[1, 1], r[2, 2]]))
    if i == 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(4,)`` ``(w, x, y, z)`` -> ``(3, 3)`` rotation."""
    q = np.asarray(q, np.float64)
    if q.shape != (4,) or not abs(np.linalg.norm(q) - 1.0) < 1e-6:
        raise ValueError(f"not a unit quaternion (4,): {q}")
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ------------------------------------------------------------------------------ the reader


def split_file(root: str | os.PathLike, split: str) -> Path:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}; got {split!r}")
    return Path(root) / f"dataset_{split}.txt"


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _is_header(line: str) -> bool:
    """A line before the pose rows: blank, or text that neither is ``image x y z qw qx qy qz``
    nor starts with an image path (a broken first row is an error, not a header)."""
    fields = line.split()
    if not fields:
        return True
    if fields[0].lower().endswith(IMAGE_SUFFIXES):
        return False
    if len(fields) == 8:
        try:
            [float(v) for v in fields[1:]]
            return False
        except ValueError:
            pass
    return True


def read_poses(root: str | os.PathLike, split: str) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """The poses of one split, without reading images: ``(names, positions (N, 3),
    quaternions (N, 4))``, every image file checked to exist. Raises :class:`DataError`
    ``'<file>:<line>: <what>'``."""
    path = split_file(root, split)
    if not path.is_file():
        raise DataError(f"{path}: no such file (a Cambridge Landmarks scene folder has dataset_train.txt and dataset_test.txt)")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot be read ({e})") from None
    names, positions, quaternions = [], [], []
    skip = 0
    while skip < min(len(HEADER), len(lines)) and _is_header(lines[skip]):
        skip += 1
    for number, line in enumerate(lines[skip:], start=skip + 1):
        fields = line.split()
        if not fields:
            continue  # trailing blank lines
        where = f"{path}:{number}"
        if len(fields) != 8:
            raise DataError(f"{where}: expected 8 fields 'image_path x y z qw qx qy qz', got {len(fields)}")
        try:
            values = np.array([float(v) for v in fields[1:]])
        except ValueError:
            raise DataError(f"{where}: the pose fields must be numbers; got {' '.join(fields[1:])!r}") from None
        if not np.all(np.isfinite(values)):
            raise DataError(f"{where}: non-finite pose value in {' '.join(fields[1:])!r}")
        if np.max(np.abs(values[:3])) > MAX_COORDINATE:
            raise DataError(f"{where}: the position {' '.join(fields[1:4])} lies beyond {MAX_COORDINATE:g} m of the "
                            f"origin; not a plausible camera centre (a wrong unit or column?)")
        q = values[3:]
        norm = float(np.linalg.norm(q))
        if norm == 0:
            raise DataError(f"{where}: the quaternion is zero")
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise DataError(f"{where}: the quaternion {' '.join(fields[4:])} has norm {norm:.4g}, not 1 "
                            f"(tolerance {QUATERNION_TOLERANCE})")
        if not (Path(root) / fields[0]).is_file():
            raise DataError(f"{where}: image {Path(root) / fields[0]} does not exist")
        names.append(fields[0])
        positions.append(values[:3])
        quaternions.append(q / norm)
    if not names:
        raise DataError(f"{path}: no images after its {skip} header lines")
    return tuple(names), np.array(positions), np.array(quaternions)


def read_split(root: str | os.PathLike, split: str, *, image_hw: tuple[int, int] | None = None) -> PoseSplit:
    """One split of a scene folder, its images resized to ``image_hw`` (area interpolation;
    None: as stored, which must then be one size). Raises :class:`DataError` (one line)."""
    names, positions, quaternions = read_poses(root, split)
    images = []
    for name in names:
        image = formats.read_image(Path(root) / name)  # DataError names an unreadable file
        if image_hw is not None and image.shape[:2] != tuple(image_hw):
            image = cv2.resize(image, (int(image_hw[1]), int(image_hw[0])), interpolation=cv2.INTER_AREA)
        if images and image.shape != images[0].shape:
            raise DataError(f"{Path(root) / name}: size {image.shape[:2]} differs from the first image's "
                            f"{images[0].shape[:2]}; give image_hw to resize")
        images.append(image)
    stacked = np.round(np.clip(np.stack(images), 0, 1) * 255).astype(np.uint8)
    return PoseSplit(names, stacked, positions, quaternions)


# ------------------------------------------------------------------------- rendered scenes


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    """A rotation by ``angle`` about coordinate ``axis`` (for perturbing a camera-from-world
    rotation in the camera's own frame: right, down, forward)."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, s, -s, c
    return r


def _valid_view(scene: scenes.Scene, start: np.ndarray, camera: scenes.Camera, hw: tuple[int, int]) -> bool:
    """The camera is reached from ``start`` without crossing a surface and sees only surfaces
    at least 0.5 m away on a coarse grid (every layout is closed: a miss means outside it)."""
    step = camera.centre - start
    length = float(np.linalg.norm(step))
    if length > 1e-9:
        t = raycast.cast(scene.primitives, start[None], (step / length)[None]).t[0]
        if not t > length + 0.3:
            return False
    h, w = hw
    grid = np.stack(np.meshgrid(np.linspace(0, w - 1, 6), np.linspace(0, h - 1, 6)), -1).reshape(-1, 2)
    depth = raycast.cast(scene.primitives, camera.centre, scenes.pixel_rays(camera, grid)).t
    return bool(np.all(np.isfinite(depth)) and depth.min() > 0.5)


def _render_split(rng, scene, cam0, hw, n, path_m, light, ambient, prefix) -> PoseSplit:
    right, forward = cam0.rotation[0], cam0.rotation[2]
    names, images, positions, quaternions = [], [], [], []
    while len(names) < n:
        # A strafing path across the view of the layout's first camera, with depth and height
        # jitter and the view turned up to 20 degrees about the vertical.
        centre = (cam0.centre + rng.uniform(-0.5, 0.5) * path_m * right + rng.uniform(-1.0, 1.0) * forward
                  + np.array([0.0, rng.uniform(-0.2, 0.2), 0.0]))
        turn = (_axis_rotation(2, math.radians(rng.uniform(-3, 3))) @ _axis_rotation(0, math.radians(rng.uniform(-5, 5)))
                @ _axis_rotation(1, math.radians(rng.uniform(-20, 20))))
        camera = scenes.Camera(cam0.k, turn @ cam0.rotation, centre)
        if not _valid_view(scene, cam0.centre, camera, hw):
            continue
        image = scenes.render(scene, camera, hw, light, ambient, supersample=2)
        gain = float(np.clip(0.45 / max(float(image.mean()), 1e-6), 0.7, 3.0))  # auto-exposure
        images.append(np.round(np.clip(image * gain, 0, 1) * 255).astype(np.uint8))
        names.append(f"{prefix}/frame{len(names) + 1:05d}.png")
        positions.append(centre)
        quaternions.append(rotation_to_quaternion(camera.rotation))
    return PoseSplit(tuple(names), np.stack(images), np.array(positions), np.array(quaternions))


def render_scene(
    seed: int = 0,
    *,
    image_hw: tuple[int, int] = (64, 96),
    n_train: int = 200,
    n_test: int = 60,
    path_m: float = 4.0,
    fov_deg: float = 70.0,
) -> dict[str, PoseSplit]:
    """A rendered PoseNet scene: ``{'train', 'test'}`` splits of one fixed random layout
    (:func:`sand_jax.data.scenes.random_scene`, procedural textures, one light), the cameras
    drawn independently along a ``path_m``-metre path across it with ``+-1`` m of depth,
    ``+-0.2`` m of height and ``+-20`` degrees of yaw (so test views lie between training
    views, as Cambridge's test sequences cover the training area). Exact poses; images
    ``(N, H, W, 3)`` uint8 (the bytes :func:`write_scene` writes)."""
    if len(image_hw) != 2 or min(image_hw) < 8:
        raise ValueError(f"image_hw must be (H, W) with sizes >= 8; got {tuple(image_hw)}")
    if n_train < 1 or n_test < 1:
        raise ValueError(f"n_train and n_test must be at least 1; got {n_train} and {n_test}")
    if not (0 < path_m < 50 and 10 <= fov_deg < 170):
        raise ValueError(f"need 0 < path_m < 50 and 10 <= fov_deg < 170; got {path_m} and {fov_deg}")
    hw = (int(image_hw[0]), int(image_hw[1]))
    rng = np.random.default_rng([seed, 7])  # 7: this module's stream of the seed
    f = (hw[1] / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    cam0, scene = scenes.random_scene(rng, hw, f, n_objects=(10, 16))
    elevation, azimuth = math.radians(rng.uniform(30, 70)), rng.uniform(-math.pi, math.pi)
    light = np.array([math.cos(elevation) * math.sin(azimuth), -math.sin(elevation), math.cos(elevation) * math.cos(azimuth)])
    ambient = float(rng.uniform(0.4, 0.6))
    return {"train": _render_split(np.random.default_rng([seed, 7, 1]), scene, cam0, hw, n_train, path_m, light, ambient, "seq1"),
            "test": _render_split(np.random.default_rng([seed, 7, 2]), scene, cam0, hw, n_test, path_m, light, ambient, "seq2")}


def write_scene(root: str | os.PathLike, splits: dict[str, PoseSplit]) -> Path:
    """Writes ``splits`` (e.g. :func:`render_scene`'s) as a Cambridge Landmarks scene folder:
    PNGs and ``dataset_<split>.txt``. Refuses a folder that already holds a split file."""
    root = Path(root)
    for split in splits:
        if split_file(root, split).exists():
            raise DataError(f"{split_file(root, split)} exists; refusing to overwrite a scene")
    for split, data in splits.items():
        rows = list(HEADER)
        for name, image, x, q in zip(data.names, data.images, data.positions, data.quaternions):
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            formats.write_image(root / name, image)
            rows.append(f"{name} " + " ".join(f"{v:.9f}" for v in (*x, *q)))
        split_file(root, split).write_text("\n".join(rows) + "\n")
    return root
