"""Building the library's C++ sources into shared libraries, once, into a validated cache.

The compiled helpers (the oneDNN convolutions, ``sand_jax.nn.onednn``; semi-global matching,
``sand_jax.sgm_cpu``) are compiled with the system's C++ compiler on first use into
``$SAND_JAX_CACHE`` (default ``~/.cache/sand_jax``), each named by a digest of its source, the
compiler command and the jaxlib version, so that a changed source or jaxlib gets its own build.

A cached library is only loaded after it is checked: beside every ``NAME.so`` the build writes
``NAME.so.json``, its size and SHA-256. A library that is missing that manifest or differs from
it (truncated by a full disk, a half-copied cache, a bit flip) would crash the process that maps
it (SIGBUS), so it is rebuilt instead, with a warning naming it. Building and checking hold a
lock on ``.NAME.so.lock`` (``fcntl.flock``), so that concurrent first uses (test workers, data
workers) build once and never see a library without its manifest; the library and the manifest
are each written under a temporary name and renamed into place (:mod:`sand_jax.atomic`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import jax

from sand_jax.atomic import atomic_path, write_text_atomic

__all__ = ["build", "cache_dir", "compiler", "damage"]


def cache_dir() -> Path:
    """Where the compiled libraries live: ``$SAND_JAX_CACHE``, else ``~/.cache/sand_jax``."""
    return Path(os.environ.get("SAND_JAX_CACHE") or Path.home() / ".cache" / "sand_jax")


def compiler(what: str, error: type[Exception]) -> str:
    """The C++ compiler's path (``$CXX``, else ``g++``), or ``error`` naming what needed it."""
    name = os.environ.get("CXX", "g++")
    cxx = shutil.which(name)
    if cxx is None:
        raise error(f"no C++ compiler ({name!r} not found) to build {what}")
    return cxx


# Part of every digest: libraries cached before manifests existed get other names, so they are
# never mistaken for damaged ones (nor loaded unchecked).
_FORMAT = b"sand_jax native cache, manifest v1\0"


def _jaxlib_version() -> str:
    return jax.lib.version_str if hasattr(jax.lib, "version_str") else jax.__version__


def library_path(stem: str, source: Path, command: Sequence[str]) -> Path:
    """The cache path of ``source`` built by ``command`` (without its ``-o OUT``)."""
    digest = hashlib.sha256(_FORMAT)
    digest.update(source.read_bytes())
    digest.update("\0".join(command).encode())
    digest.update(_jaxlib_version().encode())
    return cache_dir() / f"{stem}_{digest.hexdigest()[:16]}.so"


def _manifest(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _file_digest(path: Path) -> tuple[int, str]:
    data = path.read_bytes()
    return len(data), hashlib.sha256(data).hexdigest()


def damage(path: Path) -> str | None:
    """None if ``path`` is the library its build wrote (size and SHA-256 of its manifest), else
    why not, in a few words ("missing" where there is no library at all)."""
    if not path.is_file():
        return "missing"
    try:
        record = json.loads(_manifest(path).read_text())
        size, sha = int(record["size"]), str(record["sha256"])
    except FileNotFoundError:
        return "it has no manifest"
    except (OSError, ValueError, KeyError, TypeError):
        return "its manifest is unreadable"
    actual_size, actual_sha = _file_digest(path)
    if actual_size != size:
        return f"{actual_size} bytes where the build wrote {size}"
    if actual_sha != sha:
        return "its SHA-256 differs from the build's"
    return None


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock for building and checking ``path`` (none where the folder refuses one:
    a read-only cache can still be read)."""
    try:
        import fcntl

        fd = os.open(path.with_name(f".{path.name}.lock"), os.O_CREAT | os.O_RDWR, 0o644)
    except (ImportError, OSError):
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def build(stem: str, source: Path, command: Sequence[str], *, what: str, error: type[Exception]) -> Path:
    """The checked library of ``source``: the cached one where it matches its manifest, else
    built now (``command`` plus ``-o TEMP``), with a warning where a damaged one is replaced.

    Raises ``error`` (one line: the compiler's last line of output) where the build fails.
    """
    out = library_path(stem, source, command)
    out.parent.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        problem = damage(out)
        if problem is None:
            return out
        if problem != "missing":
            warnings.warn(f"{what}: the cached library {out} is damaged ({problem}); rebuilding it",
                          RuntimeWarning, stacklevel=3)
        with atomic_path(out) as tmp:
            proc = subprocess.run([*command, "-o", tmp], capture_output=True, text=True)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
                raise error(f"building {source.name} failed ({command[0]}): {last}")
            size, sha = _file_digest(Path(tmp))
        write_text_atomic(_manifest(out), json.dumps({"size": size, "sha256": sha, "source": source.name}) + "\n")
    return out
