"""The published PyTorch SAND weights as Flax variables: the key map from the reference
implementation's state dict to :class:`sand_jax.nn.network.SandBranch`'s variables, and the
reader of its ``.pth`` files (:func:`load_torch`; torch is imported only there, so the rest
of the library never needs it). The names are re-exported by :mod:`sand_jax.checkpoint`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sand_jax._api import Variables, init
from sand_jax._errors import CheckpointError
from sand_jax._errors import one_line as _one_line
from sand_jax.nn.network import POOL_BRANCHES, STAGES

__all__ = ["load_torch", "torch_key_map", "variables_from_state_dict"]


def _conv_bn_keys(torch_conv: str, torch_bn: str | None, flax_path: tuple[str, ...]):
    """(torch key, flax collection, flax path, kind) rows for one conv (+ BN)."""
    rows = [(f"{torch_conv}.weight", "params", (*flax_path, "conv", "kernel"), "conv")]
    if torch_bn is not None:
        rows += [
            (f"{torch_bn}.weight", "params", (*flax_path, "bn", "scale"), "vec"),
            (f"{torch_bn}.bias", "params", (*flax_path, "bn", "bias"), "vec"),
            (f"{torch_bn}.running_mean", "batch_stats", (*flax_path, "bn", "mean"), "vec"),
            (f"{torch_bn}.running_var", "batch_stats", (*flax_path, "bn", "var"), "vec"),
        ]
    return rows


def torch_key_map() -> list[tuple[str, str, tuple[str, ...], str]]:
    """Every published tensor: ``(torch key, flax collection, flax path, kind)``.

    ``kind`` is ``'conv'`` (OIHW -> HWIO) or ``'vec'``. ``num_batches_tracked`` buffers carry no
    information for inference and are accepted but not mapped.
    """
    rows = []
    for j in range(3):
        rows += _conv_bn_keys(f"firstconv.{2 * j}.0", f"firstconv.{2 * j}.1", (f"firstconv_{j}",))
    in_channels = 32
    for stage, blocks, channels, stride, _ in STAGES:
        for b in range(blocks):
            block = (f"{stage}_{b}",)
            rows += _conv_bn_keys(f"{stage}.{b}.conv1.0.0", f"{stage}.{b}.conv1.0.1", (*block, "conv1"))
            rows += _conv_bn_keys(f"{stage}.{b}.conv2.0", f"{stage}.{b}.conv2.1", (*block, "conv2"))
            if b == 0 and (stride != 1 or in_channels != channels):
                rows += _conv_bn_keys(
                    f"{stage}.0.downsample.0", f"{stage}.0.downsample.1", (*block, "downsample")
                )
            in_channels = channels
    for name, _ in POOL_BRANCHES:
        rows += _conv_bn_keys(f"{name}.1.0", f"{name}.1.1", (name,))
    rows += _conv_bn_keys("lastconv.0.0", "lastconv.0.1", ("lastconv_0",))
    rows.append(("lastconv.2.weight", "params", ("lastconv_1", "kernel"), "conv"))
    rows.append(("final.weight", "params", ("final", "kernel"), "conv"))
    return rows


def _strip_prefix(key: str) -> str:
    for prefix in ("module.", "branch."):
        if key.startswith(prefix):
            key = key[len(prefix) :]
    return key


def variables_from_state_dict(state_dict: dict[str, Any], *, source: str = "state dict") -> Variables:
    """Maps a published SAND state dict (tensors or arrays, keys with or without ``branch.``)
    to Flax variables. Raises :class:`CheckpointError` naming missing, unexpected or
    mis-shaped keys."""
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"{source}: expected a state dict, got {type(state_dict).__name__}")
    bad_keys = [k for k in state_dict if not isinstance(k, str)]
    if bad_keys:
        raise CheckpointError(f"{source}: state-dict keys must be strings; got {bad_keys[0]!r}")
    arrays = {}
    for k, v in state_dict.items():
        if k.endswith("num_batches_tracked"):
            continue  # an integer counter that inference does not use
        try:
            value = np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v)
        except Exception as e:  # e.g. a tensor type numpy cannot hold
            raise CheckpointError(f"{source}: {k} is not an array ({_one_line(e)})") from None
        if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
            # complex, bool, string or object weights have no float32 meaning: refused, not cast
            raise CheckpointError(f"{source}: {k} has dtype {value.dtype}; weights must be real numbers")
        if not np.all(np.isfinite(value)):
            raise CheckpointError(f"{source}: {k} holds non-finite values (NaN or inf)")
        arrays[_strip_prefix(k)] = value
    rows = torch_key_map()
    expected = {r[0] for r in rows}
    unexpected = sorted(k for k in arrays if k not in expected)
    missing = sorted(expected - set(arrays))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        raise CheckpointError(f"{source}: not a SAND branch: {'; '.join(parts)}")

    # Expected shapes come from the Flax module itself, so the map cannot drift from it.
    n_dims = int(arrays["final.weight"].shape[0]) if arrays["final.weight"].ndim == 4 else -1
    if n_dims < 1:
        raise CheckpointError(
            f"{source}: final.weight must be a (n_dims, 32, 1, 1) conv weight; "
            f"got shape {arrays['final.weight'].shape}"
        )
    reference = jax.eval_shape(lambda: init(jax.random.key(0), n_dims))
    variables: Variables = {"params": {}, "batch_stats": {}}
    for torch_key, collection, path, kind in rows:
        value = arrays[torch_key].astype(np.float32)
        if kind == "conv":
            if value.ndim != 4:
                raise CheckpointError(
                    f"{source}: {torch_key} must be a 4-D OIHW conv weight; got shape {value.shape}"
                )
            value = np.transpose(value, (2, 3, 1, 0))  # OIHW -> HWIO
        want = reference[collection]
        for p in path:
            want = want[p]
        if value.shape != want.shape:
            # Report both shapes in PyTorch's layout, as the user's file has them.
            to_torch = (lambda s: (s[3], s[2], s[0], s[1])) if kind == "conv" else tuple
            raise CheckpointError(
                f"{source}: {torch_key} has shape {to_torch(value.shape)}, the network needs "
                f"{to_torch(want.shape)}"
            )
        node = variables[collection]
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = jax.numpy.asarray(value)
    return variables


def load_torch(path: str | os.PathLike) -> Variables:
    """Imports a published PyTorch SAND checkpoint.

    The file is a dict whose key ``model`` is a state dict (keys with or without the
    ``branch.`` prefix of the siamese wrapper); a bare state dict is accepted too. The file
    is read with ``torch.load(weights_only=True)``, which never executes code from it.

    Returns:
      Flax variables ``{'params', 'batch_stats'}`` (n_dims from ``final.weight``).
    """
    try:
        import torch
    except ImportError as e:
        raise CheckpointError(
            "importing PyTorch checkpoints needs torch: pip install 'sand-jax[torch]'"
        ) from e
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: not a loadable PyTorch weights file ({_one_line(e)})") from None
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict with a 'model' state dict; got {type(obj).__name__}")
    return variables_from_state_dict(obj, source=str(path))
