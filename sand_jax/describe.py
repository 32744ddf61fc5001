"""Describe a folder of images: one ``.npz`` of SAND features per image
(``python -m sand_jax describe``).

Each image ``INPUT/<relative path>.<ext>`` becomes ``OUT/<relative path>.npz`` holding

- dense mode (default): ``features`` ``(ceil(H / K), ceil(W / K), D)`` float32 (float16 with
  ``half``), the map at every ``K``-th row and column from the first (``stride`` K = 1: the
  whole map);
- keypoint mode (``keypoints=N``): ``keypoints`` ``(n, 2)`` float32 ``(x, y)`` (pixel centres
  at integers, ``n <= N``, strongest first), ``descriptors`` ``(n, D)`` (bilinear samples of
  the full-resolution map, :func:`sand_jax.matching.describe`) and ``scores`` ``(n,)`` float32,
  the detector's responses (:func:`sand_jax.matching.detect_orb` or ``detect_gftt``);

and in both modes ``image_hw`` ``(2,)`` int64 and ``stride`` (int64). The descriptors are those
the model's own evaluation uses (:meth:`sand_jax.models.Model.dense`: per-group unit length
when its run trained with ``l2_normalize``).

The relative path of a file named on its own is its name; of a file found in a folder, its
path under the folder; of a glob match, its path under the glob's first folder without
wildcards. Images of one size are batched (``batch_size`` per network call).

Failures (docs/reliability.md): bad options, inputs and destinations (an output folder blocked
by a file, an existing ``.npz`` without ``overwrite``, a tile below
:data:`sand_jax.tiling.MIN_TILE`) are a :class:`DescribeError` before anything is computed or
written. An image that cannot be described is reported through ``on_error``, skipped, and
counted in the summary: one that cannot be read, a float image (TIFF, PFM-like EXR) with NaN
or inf pixels or values outside [0, 1] (e.g. 0-255: refused, never clipped), or one whose
features come out non-finite. A network whose features are non-finite for every image of the
first batch (huge weights) is a :class:`DescribeError` before anything is written. Every
``.npz`` is written under a fresh temporary name and renamed: never half-written.
"""

from __future__ import annotations

import dataclasses
import glob
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from sand_jax import matching
from sand_jax.atomic import atomic_path
from sand_jax.data import formats
from sand_jax.data.record import as_rgb_float
from sand_jax.nn.network import DEFAULT_PADDING
from sand_jax.tiling import check_tile

if TYPE_CHECKING:  # the type only: describing needs no Orbax until a MODEL string is loaded
    from sand_jax.models import Model

__all__ = [
    "DescribeError",
    "IMAGE_SUFFIXES",
    "ImageError",
    "Item",
    "MAX_BATCH_PIXELS",
    "MAX_BATCH_SIZE",
    "MAX_KEYPOINTS",
    "Options",
    "ProgressBar",
    "Summary",
    "collect_inputs",
    "describe_arrays",
    "describe_files",
    "plan_outputs",
    "read_checked_image",
]

# Bounds of the resource-sized options (stated in --help): a batch holds its images on the
# host and runs the network on all of them at once, so it is also cut at MAX_BATCH_PIXELS.
MAX_BATCH_SIZE = 256
MAX_BATCH_PIXELS = 1 << 22  # 4 Mpx per network call (a single larger image goes alone)
MAX_KEYPOINTS = 1_000_000  # sand_jax.matching.MAX_DETECT

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm")


class DescribeError(ValueError):
    """A bad argument of ``describe`` (one line naming it): nothing is computed or written."""


@dataclasses.dataclass(frozen=True)
class Item:
    """One input image: its ``path`` and the ``relative`` name its output takes."""

    path: Path
    relative: Path


@dataclasses.dataclass(frozen=True)
class Options:
    """What ``describe`` stores (module docstring).

    Attributes:
      half: float16 instead of float32 (features and descriptors).
      stride: keep every ``stride``-th row and column of the dense map (dense mode only).
      keypoints: store at most this many keypoints and their descriptors instead of the map
        (1 .. :data:`MAX_KEYPOINTS`).
      detector: ``'orb'`` or ``'gftt'`` (keypoint mode).
      tile: compute each map tile by tile (:func:`sand_jax.tiling.features_tiled`); ``None``:
        at once.
      batch_size: images of one size per network call, 1 .. :data:`MAX_BATCH_SIZE`; fewer
        where they would exceed :data:`MAX_BATCH_PIXELS` together.
      padding: the network's zero border.
    """

    half: bool = False
    stride: int = 1
    keypoints: int | None = None
    detector: str = "orb"
    tile: tuple[int, int] | None = None
    batch_size: int = 4
    padding: int = DEFAULT_PADDING

    def check(self) -> None:
        """Raises :class:`DescribeError` for inconsistent options."""
        if self.stride < 1:
            raise DescribeError(f"--stride must be >= 1, got {self.stride}")
        if self.keypoints is not None and not 1 <= self.keypoints <= MAX_KEYPOINTS:
            raise DescribeError(f"--keypoints must be 1..{MAX_KEYPOINTS}, got {self.keypoints}")
        if self.keypoints is not None and self.stride != 1:
            raise DescribeError("--stride applies to dense maps; with --keypoints the descriptors "
                                "are sampled from the full-resolution map")
        if self.detector not in ("orb", "gftt"):
            raise DescribeError(f"--detector must be orb or gftt, got {self.detector!r}")
        if not 1 <= self.batch_size <= MAX_BATCH_SIZE:
            raise DescribeError(f"--batch-size must be 1..{MAX_BATCH_SIZE}, got {self.batch_size}")
        if self.tile is not None:
            try:
                check_tile(self.tile)
            except ValueError as e:
                raise DescribeError(f"--{e}") from None
        if self.padding < 0:
            raise DescribeError(f"--padding must be >= 0, got {self.padding}")


# ------------------------------------------------------------------------------ the inputs


def _is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def _glob_root(pattern: str) -> Path:
    """The pattern's leading folders without wildcards (what match paths are relative to)."""
    parts = Path(pattern).parts
    root: list[str] = []
    for part in parts[:-1]:
        if glob.has_magic(part):
            break
        root.append(part)
    return Path(*root) if root else Path(".")


def collect_inputs(inputs: Sequence[str]) -> list[Item]:
    """Expands image files, folders (recursively; image suffixes :data:`IMAGE_SUFFIXES`) and
    glob patterns into :class:`Item` s, in a stable order.

    Raises:
      DescribeError: an input that is neither an existing file or folder nor a matching glob,
        a folder or glob without images, or two inputs whose outputs would share one name.
    """
    items: list[Item] = []
    for arg in inputs:
        path = Path(arg)
        if path.is_file():
            items.append(Item(path, Path(path.name)))
        elif path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.is_file() and _is_image(p))
            if not found:
                raise DescribeError(f"{arg}: a folder without images ({', '.join(IMAGE_SUFFIXES[:4])}, ...)")
            items += [Item(p, p.relative_to(path)) for p in found]
        elif glob.has_magic(arg):
            root = _glob_root(arg)
            found = sorted(Path(p) for p in glob.glob(arg, recursive=True) if Path(p).is_file())
            if not found:
                raise DescribeError(f"{arg}: the pattern matches no file")
            items += [Item(p, p.relative_to(root)) for p in found]
        else:
            raise DescribeError(f"{arg}: no such image, folder or matching pattern")
    seen: dict[Path, Path] = {}
    unique: list[Item] = []
    for item in items:
        key = item.relative.with_suffix(".npz")
        if key in seen:
            if seen[key].resolve() == item.path.resolve():
                continue  # the same file named twice
            raise DescribeError(
                f"{seen[key]} and {item.path} would both be written as {key}; describe them separately"
            )
        seen[key] = item.path
        unique.append(item)
    return unique


def plan_outputs(items: Sequence[Item], out_dir: str | os.PathLike, *, overwrite: bool = False) -> list[Path]:
    """The ``.npz`` path of every item under ``out_dir``, every one checked before anything is
    computed (:class:`DescribeError`, one line naming the path):

    - ``out_dir`` and every output's folder must be folders or creatable (not a file, nor under
      one) and writable;
    - an output path must not be a folder, and no two outputs may be one file (resolved paths);
    - existing files are never overwritten silently: without ``overwrite`` the first one is
      named (with how many there are).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DescribeError(f"--out {out_dir}: exists and is not a folder")
    paths = [out / item.relative.with_suffix(".npz") for item in items]
    checked: dict[Path, None] = {}
    for folder in dict.fromkeys(p.parent for p in paths):
        ancestor = folder.absolute()
        while not ancestor.exists():
            ancestor = ancestor.parent
        if ancestor in checked:
            continue
        if not ancestor.is_dir():
            raise DescribeError(f"{folder}: cannot be created: {ancestor} is a file, not a folder")
        if not os.access(ancestor, os.W_OK | os.X_OK):
            raise DescribeError(f"{folder}: cannot be created or written: {ancestor} is not writable")
        checked[ancestor] = None
    resolved: dict[Path, Path] = {}
    for p in paths:
        if p.is_dir():
            raise DescribeError(f"{p}: is a folder, where an output file is to be written")
        real = p.resolve()
        if real in resolved:
            raise DescribeError(f"{resolved[real]} and {p} are one file; describe those images separately")
        resolved[real] = p
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise DescribeError(f"{existing[0]} exists{more}; not overwritten (pass --force, or another --out)")
    return paths


# ----------------------------------------------------------------------------- the arrays


class ImageError(ValueError):
    """One image that cannot be described (it is skipped and named, like an unreadable one)."""


# Float images may overshoot [0, 1] by rounding; beyond this they are in another range.
FLOAT_RANGE_TOLERANCE = 1e-3


def read_checked_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as float32 RGB ``(H, W, 3)`` in [0, 1], as
    :func:`sand_jax.data.formats.read_image` reads it, except that a float image (e.g. a 32-bit
    TIFF) must already be finite and in [0, 1] (within :data:`FLOAT_RANGE_TOLERANCE`): NaN or
    inf pixels, or values in another range (0-255, -1..1), are an :class:`ImageError` naming
    them instead of being clipped without a word.

    Raises:
      ImageError: the float image's problem.
      sand_jax.data.record.DataError: a file that cannot be read or decoded.
    """
    raw = formats._imread_raw(path)  # the reader's own decoding (and truncated-JPEG check)
    if raw.ndim == 3 and raw.shape[2] >= 3:
        raw = raw[:, :, 2::-1]  # BGR(A) -> RGB, as read_image
    if np.issubdtype(raw.dtype, np.floating):
        finite = np.isfinite(raw)
        if not finite.all():
            bad = int(raw.size - np.count_nonzero(finite))
            raise ImageError(f"{bad} of its {raw.size} float values are NaN or inf")
        lo, hi = float(raw.min()), float(raw.max())
        if lo < -FLOAT_RANGE_TOLERANCE or hi > 1.0 + FLOAT_RANGE_TOLERANCE:
            share = float(np.mean((raw < 0.0) | (raw > 1.0)))
            hint = " (a 0-255 image stored as float? divide it by 255)" if hi <= 255.0 + FLOAT_RANGE_TOLERANCE and lo >= 0 else ""
            raise ImageError(f"a float image must lie in [0, 1], this one spans {lo:.4g}..{hi:.4g} "
                             f"({100 * share:.0f} % of its values outside){hint}; not clipped")
    return as_rgb_float(np.ascontiguousarray(raw), os.fspath(path))


F16_MAX = float(np.finfo(np.float16).max)


def describe_arrays(dense: np.ndarray, image: np.ndarray, options: Options) -> dict[str, np.ndarray]:
    """What one image's ``.npz`` holds (module docstring), from its dense map ``(H, W, D)``
    and the image ``(H, W, 3)`` float in [0, 1] (for the detector).

    Raises:
      ImageError: with ``half``, descriptors beyond float16's range (they would be stored as
        inf; e.g. a random-init network, whose outputs reach 1e6).
    """
    dtype = np.float16 if options.half else np.float32
    if options.half:
        peak = float(np.max(np.abs(dense))) if dense.size else 0.0
        if peak > F16_MAX:
            raise ImageError(f"its descriptors reach {peak:.3g}, beyond float16's {F16_MAX:.0f}; "
                             "describe it without --half")
    h, w = dense.shape[:2]
    meta = {"image_hw": np.array([h, w], np.int64), "stride": np.array(options.stride, np.int64)}
    if options.keypoints is None:
        k = options.stride
        return {"features": np.ascontiguousarray(dense[::k, ::k]).astype(dtype), **meta}
    detect = matching.detect_orb if options.detector == "orb" else matching.detect_gftt
    found = detect(image, max_keypoints=options.keypoints)[: options.keypoints]
    points = matching.keypoint_array(found)
    scores = np.array([kp.response for kp in found], np.float32)
    descriptors = np.asarray(matching.describe(dense, points)) if len(points) else np.zeros((0, dense.shape[-1]))
    return {"keypoints": points, "descriptors": descriptors.astype(dtype), "scores": scores, **meta}


@dataclasses.dataclass
class Summary:
    """The outcome of :func:`describe_files`."""

    described: int = 0
    failed: list[tuple[Path, str]] = dataclasses.field(default_factory=list)
    seconds: float = 0.0
    pixels: int = 0

    def line(self, out_dir: str | os.PathLike) -> str:
        rate = self.described / self.seconds if self.seconds > 0 else float("nan")
        text = (f"described {self.described} image{'s' * (self.described != 1)} "
                f"({self.pixels / 1e6:.2f} Mpx) in {self.seconds:.1f} s, {rate:.2f} images/s -> {out_dir}")
        if self.failed:
            text += f"; {len(self.failed)} image{'s' * (len(self.failed) != 1)} skipped (named above)"
        return text


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Writes under a fresh temporary name beside ``path`` and renames it: never a half-written
    ``.npz`` under the final name, and no fixed temporary name that could be a user's file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # into a file object: np.savez would add .npz to a bare name


def describe_files(
    model: Model,
    items: Sequence[Item],
    outputs: Sequence[Path],
    options: Options,
    *,
    on_done: Callable[[int], None] | None = None,
    on_error: Callable[[str, str], None] | None = None,
) -> Summary:
    """Reads, describes (with ``model``, :meth:`sand_jax.models.Model.dense`) and writes every
    item (``outputs`` from :func:`plan_outputs`).

    Images are read one by one and held back until ``options.batch_size`` of one size are
    waiting, or as many as make :data:`MAX_BATCH_PIXELS` (then they go through the network
    together); whatever waits at the end goes in smaller batches. An image that cannot be described (module docstring: unreadable, a float
    image not finite or not in [0, 1], non-finite features, or with ``half`` descriptors beyond
    float16) is passed to ``on_error(path, reason)`` and skipped. ``on_done(k)`` is called
    after ``k`` more items are finished (written or skipped).

    Raises:
      DescribeError: bad options; features that are non-finite for every image of the first
        batch (the network overflows: nothing is written); an output that cannot be written
        (naming it, with how many were written before it).
    """
    options.check()
    summary = Summary()
    waiting: dict[tuple[int, int], list[tuple[np.ndarray, Path, Path]]] = {}
    t0 = time.perf_counter()
    first_batch = True

    def flush(hw: tuple[int, int]) -> None:
        nonlocal first_batch
        batch = waiting.pop(hw)
        try:
            dense = model.dense(np.stack([im for im, _, _ in batch]), padding=options.padding, tile=options.tile)
        except ValueError as e:  # the inputs are checked on reading; anything left is the batch's
            for _, _, path in batch:
                fail(path, str(e))
            if on_done is not None:
                on_done(len(batch))
            return
        finite = [bool(np.all(np.isfinite(d))) for d in dense]
        if first_batch and not any(finite) and summary.described == 0:
            raise DescribeError(
                f"the network's features are not finite for any image of the first batch "
                f"({', '.join(str(p) for _, _, p in batch)}): its weights overflow; nothing written")
        first_batch = False
        for (image, out, path), d, ok in zip(batch, dense, finite):
            if not ok:
                fail(path, "its features are not finite (the network overflows on it); not stored")
                continue
            try:
                arrays = describe_arrays(d, image, options)
            except ImageError as e:
                fail(path, str(e))
                continue
            try:
                _write_npz(out, arrays)
            except OSError as e:
                raise DescribeError(f"{out}: cannot be written ({e.strerror or e}); "
                                    f"{summary.described} earlier outputs were written") from None
            summary.described += 1
            summary.pixels += hw[0] * hw[1]
        if on_done is not None:
            on_done(len(batch))

    def fail(path: Path, reason: str) -> None:
        summary.failed.append((path, reason))
        if on_error is not None:
            on_error(str(path), reason)

    for item, out in zip(items, outputs):
        try:
            image = read_checked_image(item.path)
        except (ValueError, OSError) as e:  # DataError and ImageError are ValueErrors
            fail(item.path, str(e))
            if on_done is not None:
                on_done(1)
            continue
        hw = image.shape[:2]
        waiting.setdefault(hw, []).append((image, out, item.path))
        if len(waiting[hw]) >= min(options.batch_size, max(1, MAX_BATCH_PIXELS // (hw[0] * hw[1]))):
            flush(hw)
    for hw in list(waiting):
        flush(hw)
    summary.seconds = time.perf_counter() - t0
    return summary


# ---------------------------------------------------------------------------- the progress


class ProgressBar:
    """A one-line progress bar on ``stream`` (redrawn in place on a terminal; elsewhere a
    line at every tenth of the work, so logs stay short)."""

    def __init__(self, total: int, *, stream: TextIO = sys.stderr, width: int = 30):
        self.total, self.done, self.width, self.stream = max(total, 1), 0, width, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_decile = -1
        self._drawn = False

    def _text(self) -> str:
        filled = int(self.width * self.done / self.total)
        elapsed = time.perf_counter() - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        return (f"[{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} images"
                f" {rate:.2f}/s")

    def advance(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if self.tty:
            self.stream.write("\r" + self._text())
            self._drawn = True
        else:
            decile = math.floor(10 * self.done / self.total)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(self._text() + "\n")
        self.stream.flush()

    def clear(self) -> None:
        """Erases the bar (before another line is printed on a terminal)."""
        if self.tty and self._drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()
            self._drawn = False

    def close(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
