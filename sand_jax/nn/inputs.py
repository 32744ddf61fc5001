"""What :func:`sand_jax.features` checks at its boundary: the images and the variables.

Shared by :mod:`sand_jax._api` and :mod:`sand_jax.tiling` (which both take user images and
variables), so that neither imports the other for it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["VALUE_TOLERANCE", "check_values", "n_dims_of", "prepare_images"]

Variables = dict[str, Any]


def n_dims_of(variables: Variables) -> int:
    """The descriptor dimensionality stored in ``variables``."""
    try:
        return int(variables["params"]["final"]["kernel"].shape[-1])
    except (KeyError, TypeError) as e:
        raise ValueError(
            "variables do not hold a SAND branch: expected variables['params']['final']['kernel']"
        ) from e


def standardizes_input(variables: Variables) -> bool:
    """Whether the branch of ``variables`` standardises its input: it holds
    ``params['input_norm']`` (:class:`~sand_jax.nn.network.InputStandardization`)."""
    return "input_norm" in variables["params"]


def prepare_images(images: Any) -> tuple[jax.Array, bool]:
    """Checks and converts user images to a float32 ``(B, H, W, 3)`` batch in [0, 1].

    Accepted: ``(H, W)`` grey, ``(H, W, C)`` or ``(B, H, W, C)`` with C = 1 (grey, replicated),
    3 (RGB) or 4 (RGBA, alpha dropped); uint8 (read as value / 255) or a float dtype.

    Returns:
      ``(batch, was_batched)``.
    """
    if not hasattr(images, "shape"):
        images = np.asarray(images)
    shape = tuple(images.shape)  # as the user passed it: every message names this one
    dtype = np.dtype(images.dtype)
    if len(shape) not in (2, 3, 4):
        raise ValueError(
            f"images must be (H, W), (H, W, C) or (B, H, W, C) with C in (1, 3, 4); got shape {shape}"
        )
    if len(shape) > 2 and shape[-1] not in (1, 3, 4):
        raise ValueError(
            f"images must have 1 (grey), 3 (RGB) or 4 (RGBA) channels; got shape {shape}"
        )
    if any(s == 0 for s in shape):
        raise ValueError(f"images must not be empty; got shape {shape}")
    if len(shape) == 2:
        images = images[..., None]
    batched = len(shape) == 4
    channels = images.shape[-1]
    x = jnp.asarray(images)
    if dtype == np.uint8:
        x = x.astype(jnp.float32) / 255.0
    elif jnp.issubdtype(dtype, jnp.floating):
        x = x.astype(jnp.float32)
    else:
        raise ValueError(f"images must be uint8 or floating point; got dtype {dtype}")
    if not batched:
        x = x[None]
    if channels == 1:
        x = jnp.broadcast_to(x, (*x.shape[:-1], 3))
    elif channels == 4:
        x = x[..., :3]
    return x, batched


# Resampled or colour-converted float images overshoot [0, 1] by rounding; 0..255 or 0..65535
# floats, the mistake the check is for, exceed it by far.
VALUE_TOLERANCE = 1e-3


# Two programs, not one: the weights' check compiles once per architecture, the image's
# (small) once per image shape; together they recompiled the weights' reduction for every
# new image shape (about 1.3 s of CPU each at 32 dims).
@jax.jit
def _weights_finite(variables: Variables) -> jax.Array:
    finite = jnp.array(True)
    for leaf in jax.tree.leaves(variables):
        finite &= jnp.all(jnp.isfinite(leaf))
    return finite


@jax.jit
def _image_summary(batch: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    return jnp.all(jnp.isfinite(batch)), jnp.min(batch), jnp.max(batch)


def check_values(variables: Variables, batch: jax.Array) -> None:
    """Raises ``ValueError`` on non-finite weights or a float image with values that are not
    finite or outside [0, 1] (one inf pixel would turn the whole map to NaN; 0..255 floats
    would saturate it), beyond ``VALUE_TOLERANCE``. Skipped under a transformation, where the values are not known."""
    leaves = [batch, *jax.tree.leaves(variables)]
    if any(isinstance(x, jax.core.Tracer) or not isinstance(x, (jax.Array, np.ndarray, np.generic))
           for x in leaves):
        return  # traced, or abstract (jax.ShapeDtypeStruct): no values to check
    weights_ok = np.asarray(_weights_finite(variables))
    finite, lo, hi = (np.asarray(v) for v in _image_summary(batch))
    if not weights_ok:
        raise ValueError("variables: the network weights hold non-finite values (NaN or inf)")
    if not finite:
        raise ValueError("images: hold non-finite values (NaN or inf)")
    if lo < -VALUE_TOLERANCE or hi > 1.0 + VALUE_TOLERANCE:
        raise ValueError(
            f"images: float values must lie in [0, 1]; got [{float(lo):.4g}, {float(hi):.4g}] "
            "(pass uint8, divide by 255, or clip)"
        )
