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
the model's own evaluation uses (:func:`sand_jax.protocol.dense_function`: per-group unit
length when its run trained with ``l2_normalize``).

The relative path of a file named on its own is its name; of a file found in a folder, its
path under the folder; of a glob match, its path under the glob's first folder without
wildcards. Images of one size are batched (``batch_size`` per network call). An image that
cannot be read is reported through ``on_error``, skipped, and counted in the summary.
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
from typing import Any, TextIO

import numpy as np

from sand_jax.network import DEFAULT_PADDING

__all__ = [
    "DescribeError",
    "IMAGE_SUFFIXES",
    "ImageError",
    "Item",
    "Options",
    "ProgressBar",
    "Summary",
    "collect_inputs",
    "describe_arrays",
    "describe_files",
    "plan_outputs",
]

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
      keypoints: store at most this many keypoints and their descriptors instead of the map.
      detector: ``'orb'`` or ``'gftt'`` (keypoint mode).
      tile: compute each map tile by tile (:func:`sand_jax.tiling.features_tiled`); ``None``:
        at once.
      batch_size: images of one size per network call.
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
        if self.keypoints is not None and self.keypoints < 1:
            raise DescribeError(f"--keypoints must be >= 1, got {self.keypoints}")
        if self.keypoints is not None and self.stride != 1:
            raise DescribeError("--stride applies to dense maps; with --keypoints the descriptors "
                                "are sampled from the full-resolution map")
        if self.detector not in ("orb", "gftt"):
            raise DescribeError(f"--detector must be orb or gftt, got {self.detector!r}")
        if self.batch_size < 1:
            raise DescribeError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.tile is not None and min(self.tile) < 1:
            raise DescribeError(f"--tile must be two positive integers, got {self.tile}")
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
    """The ``.npz`` path of every item under ``out_dir``.

    Existing files are never overwritten silently: without ``overwrite`` the first one is
    named in a :class:`DescribeError` (with how many there are) before anything is computed.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DescribeError(f"--out {out_dir}: exists and is not a folder")
    ancestor = out.absolute()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise DescribeError(f"--out {out_dir}: cannot be created or written under {ancestor}")
    paths = [out / item.relative.with_suffix(".npz") for item in items]
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise DescribeError(f"{existing[0]} exists{more}; not overwritten (pass --force, or another --out)")
    return paths


# ----------------------------------------------------------------------------- the arrays


class ImageError(ValueError):
    """One image that cannot be described (it is skipped and named, like an unreadable one)."""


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
    from sand_jax import matching

    detect = matching.detect_orb if options.detector == "orb" else matching.detect_gftt
    found = detect(image, max_keypoints=options.keypoints)[: options.keypoints]
    points = matching.keypoint_array(found)
    scores = np.array([kp.response for kp in found], np.float32)
    descriptors = np.asarray(matching.describe(dense, points)) if len(points) else np.zeros((0, dense.shape[-1]))
    return {"keypoints": points, "descriptors": descriptors.astype(dtype), "scores": scores, **meta}


def _dense_batch(variables: Any, images: np.ndarray, options: Options, group_sizes, l2_normalize: bool) -> np.ndarray:
    """``(B, H, W, 3)`` -> ``(B, H, W, D)`` float32, tiled or not, normalised as the model's
    evaluation does."""
    from sand_jax._api import features, normalize_groups
    from sand_jax.tiling import features_tiled

    if options.tile is None:
        dense = features(variables, images, padding=options.padding)
    else:
        dense = features_tiled(variables, images, options.tile, padding=options.padding)
    if l2_normalize:
        dense = normalize_groups(dense, tuple(group_sizes))
    return np.asarray(dense, np.float32)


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # never a half-written .npz under the final name


def describe_files(
    variables: Any,
    items: Sequence[Item],
    outputs: Sequence[Path],
    options: Options,
    *,
    group_sizes: Sequence[int] | None = None,
    l2_normalize: bool = False,
    on_done: Callable[[int], None] | None = None,
    on_error: Callable[[str, str], None] | None = None,
) -> Summary:
    """Reads, describes and writes every item (``outputs`` from :func:`plan_outputs`).

    Images are read one by one and held back until ``options.batch_size`` of one size are
    waiting (then they go through the network together); whatever waits at the end goes in
    smaller batches. An image that cannot be read (or, with ``half``, whose descriptors
    overflow float16) is passed to ``on_error(path, reason)`` and skipped. ``on_done(k)`` is called after ``k`` more items are finished (written or skipped).
    """
    from sand_jax._api import n_dims_of
    from sand_jax.data.formats import read_image

    options.check()
    sizes = tuple(group_sizes) if group_sizes else (n_dims_of(variables),)
    summary = Summary()
    waiting: dict[tuple[int, int], list[tuple[np.ndarray, Path, Path]]] = {}
    t0 = time.perf_counter()

    def flush(hw: tuple[int, int]) -> None:
        batch = waiting.pop(hw)
        dense = _dense_batch(variables, np.stack([im for im, _, _ in batch]), options, sizes, l2_normalize)
        for (image, out, path), d in zip(batch, dense):
            try:
                arrays = describe_arrays(d, image, options)
            except ImageError as e:
                fail(path, str(e))
                continue
            _write_npz(out, arrays)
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
            image = read_image(item.path)
        except (ValueError, OSError) as e:  # DataError is a ValueError
            fail(item.path, str(e))
            if on_done is not None:
                on_done(1)
            continue
        hw = image.shape[:2]
        waiting.setdefault(hw, []).append((image, out, item.path))
        if len(waiting[hw]) >= options.batch_size:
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
