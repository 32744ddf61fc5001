"""The error of unusable weights and checkpoints, shared by the Orbax reader
(:mod:`sand_jax.checkpoint`) and the PyTorch importer (:mod:`sand_jax.torch_weights`) so that
neither imports the other; users name it ``sand_jax.checkpoint.CheckpointError``."""

from __future__ import annotations


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the path or key."""


def one_line(e: BaseException, limit: int = 240) -> str:
    """The first line of an exception, shortened: Orbax and TensorStore errors can carry
    kilobytes of spec dumps that bury the reason."""
    seen = {id(e)}
    while (inner := e.__cause__ or e.__context__) is not None and id(inner) not in seen:
        seen.add(id(inner))  # the innermost error names the damaged file or array
        e = inner
    text = (str(e).strip().splitlines() or [""])[0].split(" See full TensorStore details")[0]
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}"
