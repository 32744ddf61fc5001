"""A disk cache of a deterministic pair source, reused across runs (``--data-cache DIR``).

A record of every source is a pure function of ``(seed, index)`` and the source's options
(:class:`~sand_jax.data.record.PairSource`), so it can be computed once and read back by every
later run that asks for the same one: sweeps over the optimiser, resumed runs, the regenerating
command of a shipped model. Rendering a scene pair costs 0.35-0.44 s of the two cores the
training step also wants (docs/evaluation.md, Results); reading one back costs milliseconds.

Layout: ``DIR/<key>/<seed>/<index>.npz``, where ``key`` is a digest of the source's name and
options **and of the data package's source code**, so a changed renderer never serves stale
pairs. Each file holds the record's arrays exactly (float32 images, float32 matches, bool
valid): a cached run logs the same losses as an uncached one. Files are written under a
temporary name and renamed, so concurrent runs and data workers never read half a file.

Every entry is validated on read before it is used (docs/reliability.md): each member's CRC-32
(the whole member is read, so a changed header byte fails it), the ``.npy`` header's dtype and
shape against the record's (float32 ``(H, W, 3)`` images of the source's crop, float32
``(N, 4)`` matches and bool ``(N,)`` valid of its ``n_positives``), nothing after the array's
bytes, finite images in [0, 1] and finite valid matches. An entry failing any check (or one
the zip reader cannot decode at all: an unknown compression method, a damaged stream) is
rendered again and replaced, with a :class:`CacheWarning` naming the file and the reason; a run
never dies of its cache.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sand_jax.atomic import atomic_path
from sand_jax.data.record import PairRecord, PairSource

__all__ = ["CacheWarning", "CachedSource", "cache_key", "read_entry"]

_DATA_PACKAGE = Path(__file__).parent


def _code_digest() -> str:
    """A digest of every module of ``sand_jax.data`` (the code that makes records)."""
    h = hashlib.sha256()
    for path in sorted(_DATA_PACKAGE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _jsonable(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in sorted(value.items())}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, np.ndarray):  # e.g. a photo given as an array
        return hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest() + str(value.shape)
    return repr(value)


class CacheWarning(RuntimeWarning):
    """A damaged cache entry, rendered again (the message names the file and what was wrong)."""


class _Damaged(Exception):
    """Why an entry cannot be used (internal: becomes a :class:`CacheWarning`)."""


_ARRAYS = {"image1": np.float32, "image2": np.float32, "matches": np.float32, "valid": np.bool_,
           "num_available": np.int64}


def _member(zf: zipfile.ZipFile, key: str) -> np.ndarray:
    """One ``.npy`` member read whole (so its CRC-32 is checked) and parsed from those bytes."""
    try:
        blob = zf.read(f"{key}.npy")
    except KeyError:
        raise _Damaged(f"no {key}") from None
    buffer = io.BytesIO(blob)
    version = np.lib.format.read_magic(buffer)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(buffer)  # the header only (a literal: never unpickled)
    if dtype != np.dtype(_ARRAYS[key]) or fortran:
        raise _Damaged(f"{key} is {dtype.str}{' (Fortran order)' if fortran else ''}, not {np.dtype(_ARRAYS[key]).str}")
    count = int(np.prod(shape, dtype=np.int64))
    data = blob[buffer.tell():]
    if len(data) != count * dtype.itemsize:
        raise _Damaged(f"{key}: its header's shape {shape} needs {count * dtype.itemsize} bytes, the entry holds {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def read_entry(path: str | os.PathLike, crop_hw: tuple[int, int] | None = None,
               n_positives: int | None = None) -> PairRecord:
    """The record in the cache file ``path``, validated (module docstring); ``crop_hw`` and
    ``n_positives``, where known, are the shapes it must have.

    Raises:
      ValueError: the entry is damaged or is not such a record (the message says how).
      OSError: it cannot be read.
    """
    with open(path, "rb") as f:  # an OSError here is the disk's, and the caller's to judge
        blob = f.read()
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as zf:
            arrays = {key: _member(zf, key) for key in _ARRAYS}
    except _Damaged as e:
        raise ValueError(str(e)) from None
    except Exception as e:  # noqa: BLE001
        # Whatever decoding these bytes raises, they are damaged: BadZipFile (a CRC-32 mismatch,
        # a damaged directory), NotImplementedError (an unknown compression method), LZMAError
        # or zlib.error (a damaged stream), a ValueError of a damaged .npy header, ...
        raise ValueError(f"{type(e).__name__}: {e}") from None
    image1, image2, matches, valid, available = (arrays[k] for k in _ARRAYS)
    if image1.ndim != 3 or image1.shape[2] != 3 or image2.shape != image1.shape:
        raise ValueError(f"images of shapes {image1.shape} and {image2.shape}, not two (H, W, 3)")
    if crop_hw is not None and image1.shape[:2] != tuple(crop_hw):
        raise ValueError(f"images of {image1.shape[0]}x{image1.shape[1]} px, not the source's {crop_hw[0]}x{crop_hw[1]}")
    n = matches.shape[0] if matches.ndim == 2 else -1
    if matches.ndim != 2 or matches.shape[1] != 4 or valid.shape != (n,):
        raise ValueError(f"matches {matches.shape} and valid {valid.shape}, not (N, 4) and (N,)")
    if n_positives is not None and n != n_positives:
        raise ValueError(f"{n} match rows, not the source's {n_positives}")
    for name, image in (("image1", image1), ("image2", image2)):
        if not np.all(np.isfinite(image)) or image.min(initial=0.0) < 0 or image.max(initial=0.0) > 1:
            raise ValueError(f"{name} holds values that are not finite or outside [0, 1]")
    if not np.all(np.isfinite(matches[valid])):
        raise ValueError("valid matches that are not finite")
    if available.shape != () or not int(valid.sum()) <= int(available):
        raise ValueError(f"num_available {available.tolist()} below the {int(valid.sum())} valid matches")
    return PairRecord(image1=image1, image2=image2, matches=matches, valid=valid, num_available=int(available))


def cache_key(name: str, options: dict[str, Any]) -> str:
    """The folder name of source ``name`` built with ``options`` under the current code."""
    text = json.dumps({"name": name, "options": _jsonable(options), "code": _code_digest()}, sort_keys=True)
    return f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"


class CachedSource:
    """``source`` with its records kept in ``root / key`` (module docstring).

    Args:
      source: any deterministic :class:`~sand_jax.data.record.PairSource`.
      root: the cache folder (created on first write).
      key: the source's identity (:func:`cache_key` of its name and options).
    """

    def __init__(self, source: PairSource, root: str | os.PathLike, key: str):
        if not key or "/" in key or key.startswith("."):
            raise ValueError(f"cache key {key!r} must be a plain folder name")
        self.source = source
        self.folder = Path(root) / key
        # The shapes every entry must have, where the source says (records of a source without
        # a crop, e.g. KITTI at full size, are checked for consistency only).
        crop = getattr(source, "crop_hw", None)
        self._crop_hw = (int(crop[0]), int(crop[1])) if crop is not None else None
        n = getattr(source, "n_positives", None)
        self._n_positives = int(n) if n is not None else None
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self.source)

    def __repr__(self) -> str:
        return f"CachedSource({self.source!r}, {str(self.folder)!r})"

    def _path(self, seed: int, index: int) -> Path:
        return self.folder / str(int(seed)) / f"{int(index)}.npz"

    def _read(self, path: Path) -> PairRecord | None:
        try:
            return read_entry(path, self._crop_hw, self._n_positives)
        except FileNotFoundError:
            return None  # removed since it was listed (another run's cleanup): rendered again
        except (OSError, ValueError) as e:  # a disk error, a killed writer on another FS, bit rot
            warnings.warn(f"{path}: damaged cache entry ({' '.join(str(e).split())}); rendered again",
                          CacheWarning, stacklevel=3)
            return None

    def get(self, seed: int, index: int) -> PairRecord:
        path = self._path(seed, index)
        record = self._read(path) if path.is_file() else None
        if record is not None:
            self.hits += 1
            return record
        self.misses += 1
        record = self.source.get(seed, index)  # errors (DataError) pass through uncached
        self._write(path, record)
        return record

    def _write(self, path: Path, record: PairRecord) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(
                    f, image1=record.image1, image2=record.image2, matches=record.matches,
                    valid=record.valid, num_available=np.int64(record.num_available),
                )
        except OSError:
            return  # an unwritable cache only costs speed: the record is still returned
