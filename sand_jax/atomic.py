"""Atomic file writes: a file appears under its final name whole, or not at all.

Every writer of a result others read while it may be rewritten (an exported model, a ``.npz``
of descriptors, an evaluation's JSON, a run's ``config.json`` and ``metrics.jsonl``) writes a
fresh temporary file beside the target and renames it onto the target. A reader sees the old
file or the new one, never half of either; a failed write removes its temporary file and
leaves the old file as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "check_folder", "folder_obstacle", "write_bytes_atomic", "write_text_atomic"]

TEMP_SUFFIX = ".partial"


def _plain_open_mode() -> int:
    """The mode ``open(path, 'w')`` gives a new file (0o666 less the umask): ``mkstemp``'s
    files are 0o600, which would hide a result from the other users a plain write shows it to."""
    umask = os.umask(0)  # the only portable way to read the umask is to set it
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yields the name of a fresh, empty temporary file beside ``path`` to write by name; on a
    normal exit it is renamed onto ``path`` (replacing any file there) with the mode a plain
    ``open(path, 'w')`` would give, on an exception it is removed and the exception goes on.

    The temporary name is ``.<name>.<random>.partial`` in ``path``'s folder (the same file
    system, so the rename is atomic; a random name, so no user's file is ever taken for it).
    The folder must exist. Nothing is fsynced: the rename guards against a reader seeing a
    half-written file and against a killed process, not against a power cut.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _plain_open_mode())
        os.replace(tmp, path)
    except BaseException:  # KeyboardInterrupt too: no temporary file is left behind
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` into ``path`` atomically (:func:`atomic_path`)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes; got {type(data).__name__}")
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` into ``path`` atomically (:func:`atomic_path`), encoded as
    ``Path.write_text`` encodes it."""
    if not isinstance(text, str):
        raise TypeError(f"text must be a str; got {type(text).__name__}")
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def folder_obstacle(path: str | os.PathLike) -> tuple[str, Path] | None:
    """Why ``path`` cannot be (or become) a folder this process writes into, checked before
    anything is written: ``("file", path)`` it exists and is not a folder, ``("under_file",
    ancestor)`` its nearest existing ancestor is a file, ``("read_only", ancestor)`` that
    ancestor is not writable; None where nothing stands in the way. The callers word the
    refusal (their flag, their error type)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return "file", path
    ancestor = path.absolute()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return "under_file", ancestor
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return "read_only", ancestor
    return None


def check_folder(
    path: str | os.PathLike, error: type[Exception], *, file: str, under_file: str, read_only: str
) -> None:
    """Raises ``error`` when ``path`` cannot be a folder this process writes into
    (:func:`folder_obstacle`), with the caller's wording of that kind of obstacle: ``file``,
    ``under_file`` or ``read_only``, each formatted with ``path`` (as given) and ``where`` (the
    file or the unwritable ancestor in the way)."""
    obstacle = folder_obstacle(path)
    if obstacle:
        kind, where = obstacle
        template = {"file": file, "under_file": under_file, "read_only": read_only}[kind]
        raise error(template.format(path=path, where=where))
