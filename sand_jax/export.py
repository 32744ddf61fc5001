"""The SAND network outside sand-jax's Python: ONNX (``jax2onnx``) and serialised StableHLO
(``jax.export``).

Both artefacts hold the weights and compute exactly :func:`sand_jax.features` in inference
mode: input ``images`` float32 ``(B, H, W, 3)`` in [0, 1], output ``features`` float32
``(B, H, W, n_dims)``. Neither validates or converts its input (uint8, grey, values outside
[0, 1] are the caller's job, as for :class:`sand_jax.nn.network.SandBranch`).

Shapes: the batch may be symbolic (``batch=None``, the default): one artefact then serves any
B. H and W must be fixed at export time. The network's align-corners resizes are gathers
whose taps are computed in NumPy from the concrete sizes, and its spatial pyramid pools with
windows clipped to the 1/4-scale map (``min(window, h)``) and floors the output size; with a
symbolic H or W, ``jax.export`` stops at the first of these (``InconclusiveDimensionOperation:
... < '64' is inconclusive``), and so does ``jax2onnx``, which traces through the same
machinery. :func:`check_hw` refuses a missing size with that reason.

The ONNX conversion traces the network with ``conv_impl='xla'`` (the custom VJP of
:mod:`sand_jax.nn.conv` only changes gradients; the forward convolutions are the same
``lax.conv_general_dilated``). ``jax2onnx`` is an optional dependency: ``pip install
'sand-jax[export]'``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from sand_jax._api import _module, check_values
from sand_jax.atomic import write_bytes_atomic
from sand_jax.nn.network import DEFAULT_PADDING

__all__ = [
    "ExportError",
    "INPUT_NAME",
    "OUTPUT_NAME",
    "check_hw",
    "check_output_path",
    "check_output_paths",
    "export_onnx",
    "export_stablehlo",
    "load_stablehlo",
    "network_function",
]

INPUT_NAME = "images"
OUTPUT_NAME = "features"

_DYNAMIC_HW_REASON = (
    "H and W must be fixed (pass --hw H,W / hw=(H, W)): the network's align-corners resizes "
    "take their taps from the concrete sizes and its pyramid clips and floors its pooling "
    "windows by them, which neither jax.export nor jax2onnx can trace with a symbolic size; "
    "only the batch may be dynamic"
)


class ExportError(ValueError):
    """An export that cannot be made (one line naming the problem)."""


def check_hw(hw: Any) -> tuple[int, int]:
    """``(H, W)`` as two positive ints; ``None`` (dynamic size) is refused with the reason."""
    if hw is None:
        raise ExportError(f"dynamic spatial size is not supported: {_DYNAMIC_HW_REASON}")
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ExportError(f"hw must be two integers (H, W), got {hw!r}") from None
    if h < 1 or w < 1:
        raise ExportError(f"hw must be positive, got {(h, w)}")
    return h, w


def _check_batch(batch: int | None) -> int | None:
    if batch is not None and (isinstance(batch, bool) or int(batch) < 1):
        raise ExportError(f"batch must be a positive integer or None (dynamic), got {batch!r}")
    return None if batch is None else int(batch)


def network_function(variables: dict[str, Any], *, padding: int = DEFAULT_PADDING):
    """``images (B, H, W, 3) float32 -> (B, H, W, n_dims)``, the weights closed over (they
    become constants of the exported program). Raises on non-finite weights."""
    check_values(variables, jnp.zeros((1, 1, 1, 3), jnp.float32))
    module = _module(variables, int(padding), conv_impl="xla")
    variables = jax.tree.map(jnp.asarray, variables)

    def forward(images: jax.Array) -> jax.Array:
        return module.apply(variables, images, train=False)

    return forward


def check_output_path(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """``path`` as a file that may be written: refused (:class:`ExportError`) where it
    exists and ``overwrite`` is false, is a folder, its folder does not exist (or is a file),
    or its folder is not writable."""
    path = Path(path)
    if path.is_dir():
        raise ExportError(f"{path}: is a folder, not a file")
    if path.exists() and not overwrite:
        raise ExportError(f"{path}: exists; not overwritten (pass overwrite=True / --force)")
    parent = path.parent
    if not parent.is_dir():
        what = "is a file" if parent.exists() else "does not exist"
        raise ExportError(f"{path}: its folder {parent} {what}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ExportError(f"{path}: its folder {parent} is not writable")
    return path


def check_output_paths(paths: Sequence[str | os.PathLike], overwrite: bool = False) -> list[Path]:
    """:func:`check_output_path` for each of several outputs, and no two of them one file:
    paths are compared resolved (``out/s.bin`` and ``out/./s.bin``, a symlink, a hard link),
    so that one artefact can never silently replace the other."""
    checked = [check_output_path(p, overwrite) for p in paths]
    seen: dict[Path, Path] = {}
    for p in checked:
        real = p.resolve()
        for q_real, q in seen.items():
            if real == q_real or (p.exists() and q.exists() and os.path.samefile(p, q)):
                raise ExportError(f"{q} and {p} are one file; give each output its own path")
        seen[real] = p
    return checked


@contextlib.contextmanager
def _quiet_jax2onnx():
    """jax2onnx 0.12.5 prints ``DEBUG: conv_dtype_enum=...`` on stdout for every convolution
    and logs warnings for plugins of packages that are not installed, and onnx_ir for the
    untyped shape constants of the resizes' gathers; none of it is ours to show."""
    loggers = [logging.getLogger(name) for name in ("jax2onnx", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def export_onnx(
    variables: dict[str, Any],
    path: str | os.PathLike,
    *,
    hw: tuple[int, int],
    batch: int | None = None,
    padding: int = DEFAULT_PADDING,
    opset: int = 23,
    overwrite: bool = False,
) -> Path:
    """Writes the network as an ONNX model.

    Args:
      variables: SAND variables (:func:`sand_jax.init`, ``checkpoint.load``, ``load_torch``).
      path: the ``.onnx`` file to write (refused if it exists, unless ``overwrite``).
      hw: the fixed ``(H, W)`` of the input (see the module docstring for why it is fixed).
      batch: a fixed batch size, or ``None`` for a symbolic ``B``.
      padding: the network's zero border (50 for the published weights).
      opset: the ONNX opset.

    Returns:
      ``path``. The graph's input is ``images`` float32 ``(B, H, W, 3)``, its output
      ``features`` float32 ``(B, H, W, n_dims)``.
    """
    h, w = check_hw(hw)
    batch = _check_batch(batch)
    path = check_output_path(path, overwrite)
    try:
        with _quiet_jax2onnx():
            from jax2onnx import to_onnx
    except ImportError as e:
        raise ExportError(f"ONNX export needs jax2onnx: pip install 'sand-jax[export]' ({e})") from None
    forward = network_function(variables, padding=padding)
    with _quiet_jax2onnx():
        model = to_onnx(
            forward,
            [("B" if batch is None else batch, h, w, 3)],
            model_name="sand_features",
            opset=opset,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
        )
    write_bytes_atomic(path, model.SerializeToString())
    return path


def export_stablehlo(
    variables: dict[str, Any],
    path: str | os.PathLike,
    *,
    hw: tuple[int, int],
    batch: int | None = None,
    padding: int = DEFAULT_PADDING,
    overwrite: bool = False,
) -> Path:
    """Writes the network as serialised ``jax.export`` StableHLO (weights included).

    Reload with :func:`load_stablehlo` or ``jax.export.deserialize(bytearray(data))``; its
    ``.call(images)`` takes float32 ``(B, H, W, 3)`` (any B when ``batch`` is ``None``) and
    returns ``(B, H, W, n_dims)``. The program runs on the platform it was exported for
    (this process's default backend).
    """
    h, w = check_hw(hw)
    batch = _check_batch(batch)
    path = check_output_path(path, overwrite)
    forward = jax.jit(network_function(variables, padding=padding))
    if batch is None:
        (b,) = jax.export.symbolic_shape("B")
    else:
        b = batch
    exported = jax.export.export(forward)(jax.ShapeDtypeStruct((b, h, w, 3), jnp.float32))
    write_bytes_atomic(path, exported.serialize())
    return path


def load_stablehlo(path: str | os.PathLike) -> jax.export.Exported:
    """Reads a file written by :func:`export_stablehlo` (``jax.export.deserialize``)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ExportError(f"{path}: cannot be read ({e.strerror})") from None
    try:
        return jax.export.deserialize(bytearray(data))
    except Exception as e:  # flatbuffers raise several types for a file of another kind
        raise ExportError(f"{path}: not a serialised jax.export program ({type(e).__name__})") from None
