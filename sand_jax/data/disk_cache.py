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
temporary name and renamed, so concurrent runs and data workers never read half a file; an
unreadable file is rendered again and replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sand_jax.atomic import atomic_path
from sand_jax.data.record import PairRecord, PairSource

__all__ = ["CachedSource", "cache_key"]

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
            with np.load(path, allow_pickle=False) as z:
                record = PairRecord(
                    image1=z["image1"], image2=z["image2"], matches=z["matches"], valid=z["valid"],
                    num_available=int(z["num_available"]),
                )
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            return None  # missing, or damaged (a disk error, a killed writer on another FS)
        return record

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
