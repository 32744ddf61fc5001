"""How every program's ``main`` ends on bad input: one ``PROG: error: ...`` line and exit 2.

The library reports a bad argument, file or flag as a ``ValueError`` whose message is one line
naming it (its own types are subclasses: ``CheckpointError``, ``ModelSpecError``,
``PretrainedError``, ``DataError``, ``ExportError``, ``DescribeError``, ``train``'s
``ConfigError``); the file system reports a path it cannot use (a folder where a file is to be
written, a full disk, no permission) as an ``OSError``. :func:`run_main` runs a program's body
and turns those, and the program's own error types, into one line on stderr and exit status 2,
instead of a traceback (docs/reliability.md, class 1). Anything else (``TypeError``,
``KeyError``, ``AssertionError``, ...) is a bug and keeps its traceback; so does every error
when the environment sets ``SAND_JAX_TRACEBACK=1`` (for a bug report).

Every ``python -m`` program of the project ends through here: the evaluation scripts through
``eval.common.cli``, the trainers through ``train.rundir.exit_status``, ``train.pretrained`` and
``python -m sand_jax export|describe`` directly.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import TextIO

__all__ = ["INPUT_ERRORS", "TRACEBACK_ENV", "error_line", "guard", "run_main"]

# What bad input raises: the library's one-line ValueErrors and the file system's OSErrors.
INPUT_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)
TRACEBACK_ENV = "SAND_JAX_TRACEBACK"
_PROJECT_PACKAGES = ("sand_jax", "train", "eval", "bench")


def error_line(error: BaseException) -> str:
    """``error`` as one line: an ``OSError`` as ``FILE: reason`` (both files of a rename), the
    project's errors as their message, any other ``ValueError`` with its type (it came from
    underneath: NumPy, JAX, the standard library) and the hint to get its traceback."""
    if isinstance(error, OSError) and error.strerror:
        files = [str(f) for f in (error.filename, error.filename2) if f is not None]
        text = f"{' -> '.join(files)}: {error.strerror}" if files else error.strerror
    else:
        text = str(error)
    text = " ".join(text.split()) or type(error).__name__
    own = type(error).__module__.split(".")[0] in _PROJECT_PACKAGES
    if not own and not isinstance(error, OSError):
        text = f"{type(error).__name__}: {text} ({TRACEBACK_ENV}=1 shows where)"
    return text


def run_main(
    prog: str,
    body: Callable[[], int | None],
    *,
    errors: Sequence[type[BaseException]] = (),
    codes: Mapping[type[BaseException], int] | None = None,
    stream: TextIO | None = None,
) -> int:
    """Runs ``body()`` and returns its exit status (``None`` is 0).

    Args:
      prog: the program's name as the error line starts, e.g. ``'python -m eval.stereo'``
        (``''``: the line starts with ``error:``, as the trainers' always have).
      body: the program; its return value is the exit status.
      errors: the program's own input-error types (beyond :data:`INPUT_ERRORS`), exit 2.
      codes: error types with another exit status (e.g. a run stopped on a non-finite loss:
        3), checked first and in order.
      stream: where the line goes (default ``sys.stderr``).
    """
    try:
        status = body()
    except Exception as e:  # noqa: BLE001 (re-raised unless it is an input error)
        code = next((c for t, c in (codes or {}).items() if isinstance(e, t)), None)
        if code is None and isinstance(e, (*INPUT_ERRORS, *errors)):
            code = 2
        if code is None or os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            raise
        prefix = f"{prog}: error" if prog else "error"
        print(f"{prefix}: {error_line(e)}", file=stream or sys.stderr)
        return code
    return 0 if status is None else int(status)


def guard(
    prog: str, *, errors: Sequence[type[BaseException]] = (),
    codes: Mapping[type[BaseException], int] | None = None,
) -> Callable[[Callable[..., int | None]], Callable[..., int]]:
    """Decorates ``main(argv=None) -> int`` to end through :func:`run_main`."""

    def decorate(main: Callable[..., int | None]) -> Callable[..., int]:
        @functools.wraps(main)
        def wrapped(argv: Sequence[str] | None = None) -> int:
            return run_main(prog, lambda: main(argv), errors=errors, codes=codes)

        return wrapped

    return decorate
