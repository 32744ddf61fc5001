"""Readers and writers for the file formats the correspondence sources use.

Every reader raises :class:`~sand_jax.data.record.DataError` naming the file when it is
missing, truncated or malformed, instead of returning a silently wrong array.

Formats:
- images: anything OpenCV reads (8/16 bit, grey or colour), returned float32 RGB in [0, 1];
- KITTI disparity PNG: uint16, ``d = value / 256``, 0 = invalid;
- KITTI flow PNG: uint16 RGB, ``(u, v) = (R - 2^15) / 64, (G - 2^15) / 64``, B = validity
  (OpenCV stores the channels as BGR, which the reader and writer undo);
- PFM (Middlebury): ``PF`` (3 channels) / ``Pf`` (1 channel) header, width and height, a scale
  whose sign gives the byte order (negative = little-endian), float32 rows stored bottom to
  top; ``inf`` marks invalid disparities;
- ``.flo`` (Middlebury flow): float32 magic 202021.25, int32 width, int32 height, then
  interleaved (u, v) float32 rows, little-endian; values above 1e9 mean unknown;
- KITTI velodyne ``.bin``: float32 records ``(x, y, z, reflectance)``, 16 bytes each;
- KITTI odometry ``calib.txt``: lines ``P0: ...`` to ``P3: ...`` (3x4 row-major) and ``Tr: ...``
  (3x4 velodyne -> cam0), other keys ignored; ``poses/XX.txt``: one row-major 3x4 matrix per
  line (cam0 of frame i in cam0 of frame 0); ``times.txt``: one time in seconds per line.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from sand_jax.data.record import DataError, as_rgb_float

__all__ = [
    "FLO_MAGIC",
    "read_depth",
    "read_flo",
    "read_image",
    "read_kitti_calib",
    "read_kitti_disparity",
    "read_kitti_flow",
    "read_kitti_poses",
    "read_kitti_times",
    "read_pfm",
    "read_velodyne",
    "write_flo",
    "write_image",
    "write_kitti_calib",
    "write_kitti_disparity",
    "write_kitti_flow",
    "write_kitti_poses",
    "write_kitti_times",
    "write_pfm",
    "write_velodyne",
]

FLO_MAGIC = np.float32(202021.25)
_FLO_UNKNOWN = 1e9

PathLike = str | os.PathLike


def _require(path: PathLike) -> str:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"missing file: {path}")
    return path


JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"


def _imread_raw(path: PathLike) -> np.ndarray:
    path = _require(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DataError(f"could not read image {path}: {e.strerror}") from None
    # libjpeg decodes a truncated JPEG with a warning on stderr only, filling the missing rows
    # with grey; a complete one ends with the end-of-image marker (some writers pad with zeros).
    if data[:2] == JPEG_START and not data.rstrip(b"\x00").endswith(JPEG_END):
        raise DataError(f"truncated JPEG {path} (no end-of-image marker)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise DataError(f"could not decode image {path} (corrupt or unsupported)")
    return image


def _imwrite(path: PathLike, image: np.ndarray) -> None:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if not cv2.imwrite(path, image):
        raise DataError(f"could not write image {path}")


# --- images ------------------------------------------------------------------------------


def read_image(path: PathLike) -> np.ndarray:
    """Reads an image file as float32 RGB ``(H, W, 3)`` in [0, 1] (grey is replicated)."""
    image = _imread_raw(path)
    if image.ndim == 3 and image.shape[2] >= 3:
        image = cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2RGB)
    return as_rgb_float(image, os.fspath(path))


def write_image(path: PathLike, image: np.ndarray) -> None:
    """Writes ``(H, W)`` grey or ``(H, W, 3)`` RGB, uint8 or float in [0, 1], as 8-bit."""
    image = np.asarray(image)
    if np.issubdtype(image.dtype, np.floating):
        image = np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, 3); got {image.shape}")
    _imwrite(path, image)


# --- KITTI disparity / flow PNG -------------------------------------------------------------


def read_kitti_disparity(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """KITTI disparity PNG -> ``(disparity (H, W) float32, valid (H, W) bool)``.

    Invalid pixels (stored 0) have disparity 0.
    """
    raw = _imread_raw(path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DataError(
            f"{os.fspath(path)}: a KITTI disparity PNG is single-channel uint16; "
            f"got {raw.dtype} with shape {raw.shape}"
        )
    return raw.astype(np.float32) / 256.0, raw > 0


def write_kitti_disparity(
    path: PathLike, disparity: np.ndarray, valid: np.ndarray | None = None
) -> None:
    """Writes ``disparity (H, W)`` (px, ``[0, 256)``) as a KITTI uint16 PNG; invalid -> 0.

    Valid disparities are stored as ``max(1, round(d * 256))`` so that they stay valid.
    """
    disparity = np.asarray(disparity, np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be (H, W); got {disparity.shape}")
    ok = np.isfinite(disparity) & (disparity > 0)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if np.any(disparity[ok] >= 65535 / 256):
        raise ValueError("disparities must be below 256 px to fit a KITTI PNG")
    raw = np.zeros(disparity.shape, np.uint16)
    raw[ok] = np.maximum(1, np.round(disparity[ok] * 256)).astype(np.uint16)
    _imwrite(path, raw)


def read_kitti_flow(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG -> ``(flow (H, W, 2) float32 (u, v), valid (H, W) bool)``."""
    raw = _imread_raw(path)
    if raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint16:
        raise DataError(
            f"{os.fspath(path)}: a KITTI flow PNG is 3-channel uint16; "
            f"got {raw.dtype} with shape {raw.shape}"
        )
    # OpenCV returns BGR: channel 2 holds u (the PNG's red), 1 holds v, 0 the validity.
    flow = (raw[:, :, [2, 1]].astype(np.float32) - 2.0**15) / 64.0
    return flow, raw[:, :, 0] > 0


def write_kitti_flow(path: PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Writes ``flow (H, W, 2)`` as a KITTI uint16 PNG (|flow| below 512 px)."""
    flow = np.asarray(flow, np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2); got {flow.shape}")
    ok = np.all(np.isfinite(flow), axis=2)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    enc = np.round(np.where(ok[:, :, None], flow, 0.0) * 64.0 + 2.0**15)
    if enc.min() < 0 or enc.max() > 65535:
        raise ValueError("flow must lie within +-512 px to fit a KITTI PNG")
    raw = np.zeros(flow.shape[:2] + (3,), np.uint16)
    raw[:, :, 2] = enc[:, :, 0]
    raw[:, :, 1] = enc[:, :, 1]
    raw[:, :, 0] = ok
    _imwrite(path, raw)


# --- PFM --------------------------------------------------------------------------------------


def read_pfm(path: PathLike) -> np.ndarray:
    """Reads a PFM file as float32 ``(H, W)`` (``Pf``) or ``(H, W, 3)`` (``PF``), top row first."""
    path = _require(path)
    with open(path, "rb") as f:
        data = f.read()
    # The header is four whitespace-separated tokens: kind, width, height, scale.
    tokens, pos = [], 0
    while len(tokens) < 4 and pos < len(data):
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    pos += 1  # The single whitespace character ending the header.
    if len(tokens) < 4 or tokens[0] not in (b"PF", b"Pf"):
        raise DataError(f"{path}: not a PFM file (header {data[:16]!r})")
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError:
        raise DataError(f"{path}: malformed PFM header {b' '.join(tokens)!r}") from None
    if width <= 0 or height <= 0 or scale == 0:
        raise DataError(f"{path}: bad PFM size {width}x{height} or scale {scale}")
    channels = 3 if tokens[0] == b"PF" else 1
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    count = width * height * channels
    if len(data) - pos < count * 4:
        raise DataError(
            f"{path}: truncated PFM: {len(data) - pos} data bytes for {width}x{height}x{channels}"
        )
    array = np.frombuffer(data, dtype, count, pos).astype(np.float32)
    array = array.reshape((height, width, channels) if channels == 3 else (height, width))
    return np.ascontiguousarray(array[::-1])  # Stored bottom row first.


def write_pfm(path: PathLike, array: np.ndarray, *, little_endian: bool = True) -> None:
    """Writes float ``(H, W)`` or ``(H, W, 3)`` as PFM (scale 1, sign = byte order)."""
    array = np.asarray(array, np.float32)
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) arrays; got {array.shape}")
    kind = b"PF" if array.ndim == 3 else b"Pf"
    h, w = array.shape[:2]
    scale = b"-1.0" if little_endian else b"1.0"
    body = np.ascontiguousarray(array[::-1]).astype("<f4" if little_endian else ">f4")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "wb") as f:
        f.write(kind + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n" + body.tobytes())


# --- .flo -------------------------------------------------------------------------------------


def read_flo(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads a Middlebury ``.flo`` file: ``(flow (H, W, 2) float32, valid (H, W) bool)``.

    Unknown flow (|u| or |v| above 1e9, or non-finite) is invalid.
    """
    path = _require(path)
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 12 or np.frombuffer(data, "<f4", 1)[0] != FLO_MAGIC:
        raise DataError(f"{path}: not a .flo file (bad magic number)")
    w, h = (int(v) for v in np.frombuffer(data, "<i4", 2, 4))
    if w <= 0 or h <= 0 or w * h > 1 << 28:
        raise DataError(f"{path}: bad .flo size {w}x{h}")
    if len(data) < 12 + 8 * w * h:
        raise DataError(f"{path}: truncated .flo: {len(data) - 12} data bytes for {w}x{h}x2")
    flow = np.frombuffer(data, "<f4", 2 * w * h, 12).reshape(h, w, 2).astype(np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.all(np.isfinite(flow) & (np.abs(flow) < _FLO_UNKNOWN), axis=2)
    return flow, valid


def write_flo(path: PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Writes ``flow (H, W, 2)`` as ``.flo``; invalid pixels are stored as 1e10 (unknown)."""
    flow = np.array(flow, np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2); got {flow.shape}")
    if valid is not None:
        flow[~np.asarray(valid, bool)] = 1e10
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "wb") as f:
        f.write(FLO_MAGIC.astype("<f4").tobytes())
        f.write(np.array([flow.shape[1], flow.shape[0]], "<i4").tobytes())
        f.write(flow.astype("<f4").tobytes())


# --- depth maps -------------------------------------------------------------------------------


def read_depth(path: PathLike, *, depth_scale: float | None = None) -> np.ndarray:
    """Reads a z-depth map as float32 ``(H, W)`` metres; invalid pixels are 0.

    ``.png`` (16-bit, the RGB-D convention): ``depth = value / depth_scale``, 0 = invalid; the
    scale differs between datasets (e.g. 1000 or 5000), so it must be given. ``.npy`` and
    ``.pfm`` hold metres directly; non-finite and non-positive values are invalid.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".png":
        if depth_scale is None or not depth_scale > 0:
            raise DataError(f"{path}: PNG depth needs a positive depth_scale (units per metre)")
        raw = _imread_raw(path)
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8):
            raise DataError(f"{path}: depth PNG must be single-channel; got shape {raw.shape}")
        depth = raw.astype(np.float32) / np.float32(depth_scale)
    elif ext == ".npy":
        try:
            depth = np.load(_require(path), allow_pickle=False).astype(np.float32)
        except (ValueError, OSError, EOFError) as e:
            raise DataError(f"{path}: unreadable .npy depth ({e})") from None
    elif ext == ".pfm":
        depth = read_pfm(path)
    else:
        raise DataError(f"{path}: unsupported depth format {ext!r} (use .png, .npy or .pfm)")
    if depth.ndim != 2:
        raise DataError(f"{path}: depth must be (H, W); got shape {depth.shape}")
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


# --- KITTI velodyne and odometry text files ---------------------------------------------------


def read_velodyne(path: PathLike) -> np.ndarray:
    """Reads a KITTI velodyne scan: ``(N, 4)`` float32 ``(x, y, z, reflectance)``."""
    path = _require(path)
    size = os.path.getsize(path)
    if size % 16:
        raise DataError(
            f"{path}: velodyne scan of {size} bytes is not a whole number of 16-byte points "
            "(truncated or not a KITTI .bin)"
        )
    return np.fromfile(path, "<f4").reshape(-1, 4)


def write_velodyne(path: PathLike, points: np.ndarray) -> None:
    """Writes ``points (N, 4)`` (or ``(N, 3)``, reflectance 0) as a KITTI ``.bin``."""
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4); got {points.shape}")
    if points.shape[1] == 3:
        points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], axis=1)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    points.astype("<f4").tofile(path)


def _text_lines(path: str) -> list[str]:
    """The lines of a UTF-8 text file; a file that is not text (a binary put where a
    calibration, pose or times file belongs) is a DataError naming it and the first bad
    byte, not a raw UnicodeDecodeError."""
    try:
        with open(path, encoding="utf-8") as f:
            return f.readlines()
    except UnicodeDecodeError as e:
        raise DataError(
            f"{path}: not a text file (byte {e.object[e.start:e.start + 1]!r} at offset {e.start} is not UTF-8)"
        ) from None


def _numbers(path: str, lineno: int, text: str, count: int | None) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], np.float64)
    except ValueError:
        raise DataError(f"{path}:{lineno}: non-numeric entry in {text.strip()!r}") from None
    if count is not None and values.size != count:
        raise DataError(f"{path}:{lineno}: expected {count} numbers, found {values.size}")
    if not np.all(np.isfinite(values)):
        raise DataError(f"{path}:{lineno}: non-finite number")
    return values


def read_kitti_calib(path: PathLike) -> dict[str, np.ndarray]:
    """Reads a KITTI odometry ``calib.txt``: ``{'P0'..'P3': (3, 4), 'Tr': (3, 4)}``.

    ``Tr`` maps velodyne points into (rectified) cam0 coordinates; ``P_k`` projects cam0
    coordinates into camera k's image (its baseline is folded into the last column).
    """
    path = _require(path)
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(_text_lines(path), 1):
        if ":" not in line:
            if line.strip():
                raise DataError(f"{path}:{lineno}: expected 'KEY: values', got {line.strip()!r}")
            continue
        key, values = line.split(":", 1)
        key = key.strip()
        if key in ("P0", "P1", "P2", "P3", "Tr"):
            out[key] = _numbers(path, lineno, values, 12).reshape(3, 4)
    missing = [k for k in ("P0", "P1", "P2", "P3", "Tr") if k not in out]
    if missing:
        raise DataError(f"{path}: calibration lacks {', '.join(missing)}")
    return out


def write_kitti_calib(path: PathLike, p: Sequence[np.ndarray], tr: np.ndarray) -> None:
    """Writes ``calib.txt`` from four ``(3, 4)`` projections ``p`` and ``tr (3, 4)``."""
    if len(p) != 4:
        raise ValueError(f"need the four projections P0..P3; got {len(p)}")
    rows = {f"P{k}": np.asarray(m, np.float64) for k, m in enumerate(p)}
    rows["Tr"] = np.asarray(tr, np.float64)[:3]
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        for key, m in rows.items():
            if m.shape != (3, 4):
                raise ValueError(f"{key} must be (3, 4); got {m.shape}")
            f.write(f"{key}: " + " ".join(f"{v:.12e}" for v in m.reshape(-1)) + "\n")


RIGID_TOLERANCE = 1e-4  # |R^T R - I| of poses printed with 6-7 significant digits is ~1e-6


def is_rigid(m: np.ndarray, tolerance: float = RIGID_TOLERANCE) -> bool:
    """Whether ``m (4, 4)`` is a rigid transform: bottom row (0, 0, 0, 1), an orthonormal
    rotation with determinant +1 (within ``tolerance``), finite."""
    m = np.asarray(m, np.float64)
    r = m[:3, :3]
    return bool(
        np.all(np.isfinite(m)) and np.allclose(m[3], [0, 0, 0, 1])
        and np.abs(r.T @ r - np.eye(3)).max() <= tolerance and np.linalg.det(r) > 0
    )


def read_kitti_poses(path: PathLike) -> np.ndarray:
    """Reads ``poses/XX.txt`` as ``(N, 4, 4)``: cam0 of frame i -> cam0 of frame 0. Every line
    must be a rigid transform (:func:`is_rigid`)."""
    path = _require(path)
    poses = []
    for lineno, line in enumerate(_text_lines(path), 1):
        if line.strip():
            m = np.eye(4)
            m[:3] = _numbers(path, lineno, line, 12).reshape(3, 4)
            if not is_rigid(m):
                raise DataError(f"{path}:{lineno}: not a rigid transform (rotation not orthonormal with det +1)")
            poses.append(m)
    if not poses:
        raise DataError(f"{path}: no poses")
    return np.stack(poses)


def write_kitti_poses(path: PathLike, poses: np.ndarray) -> None:
    """Writes ``poses (N, 4, 4)`` or ``(N, 3, 4)`` one row-major 3x4 per line."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4); got {poses.shape}")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        for m in poses:
            f.write(" ".join(f"{v:.12e}" for v in m[:3].reshape(-1)) + "\n")


def read_kitti_times(path: PathLike) -> np.ndarray:
    """Reads ``times.txt``: ``(N,)`` float64 seconds."""
    path = _require(path)
    rows = [(i, line) for i, line in enumerate(_text_lines(path), 1) if line.strip()]
    return np.array([_numbers(path, i, line, 1)[0] for i, line in rows], np.float64)


def write_kitti_times(path: PathLike, times: Sequence[float] | np.ndarray) -> None:
    """Writes ``times (N,)`` one per line."""
    times = np.asarray(times, np.float64).reshape(-1)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        f.writelines(f"{t:.6e}\n" for t in times)
