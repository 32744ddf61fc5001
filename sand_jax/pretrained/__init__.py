"""Pretrained SAND weights shipped inside the package, and the packer that makes them.

``variables, config = sand_jax.pretrained.load("32D-GL")`` returns the variables pytree
``{'params', 'batch_stats'}`` (float32) and the training run's config; the MODEL string
``pretrained:32D-GL`` names the same network to every command that takes a model (the eval
scripts, ``describe``, ``export``, the trainers' ``--features``; :mod:`sand_jax.models`).

Each model lives in this package's folder ``sand_jax/pretrained/``: its arrays in one or more
``.npz`` shards of at most :data:`SHARD_BYTES` (``NAME.npz``, then ``NAME.1.npz``, ...: the
parameters in float16, the batch-norm statistics in float32, since running variances can exceed
float16's range) and ``NAME.json``, its card: the SHA-256 of every shard (checked on every
load), the run's config and step, the command that regenerates it, the training time and the held-out scores
(``docs/pretrained.md`` tells its story). :func:`pack` writes both from a training run.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sand_jax.atomic import write_bytes_atomic

__all__ = ["PretrainedError", "WEIGHTS_DIR", "available", "card", "load", "pack"]

WEIGHTS_DIR = Path(__file__).parent
_PARAMS_DTYPE = np.float16
# Each shard's raw size bound: a compressed shard stays below 5 MB (no large files in the tree).
SHARD_BYTES = 4_000_000


class PretrainedError(ValueError):
    """An unknown model name, or shipped files that are missing, damaged or inconsistent (the
    message is one line and names the file)."""


def available() -> tuple[str, ...]:
    """The names of the shipped models (sorted), e.g. ``('32D-GL',)``."""
    if not WEIGHTS_DIR.is_dir():
        return ()
    return tuple(sorted(p.stem for p in WEIGHTS_DIR.glob("*.json") if (WEIGHTS_DIR / f"{p.stem}.npz").is_file()))


def _shard_name(name: str, index: int) -> str:
    return f"{name}.npz" if index == 0 else f"{name}.{index}.npz"


def _shards(arrays: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    """The arrays split, in sorted order, into shards of at most SHARD_BYTES raw bytes each (a
    larger single array gets a shard of its own)."""
    shards: list[dict[str, np.ndarray]] = [{}]
    size = 0
    for key in sorted(arrays):
        nbytes = arrays[key].nbytes
        if shards[-1] and size + nbytes > SHARD_BYTES:
            shards.append({})
            size = 0
        shards[-1][key] = arrays[key]
        size += nbytes
    return shards


def _paths(name: str, root: Path) -> tuple[Path, Path]:
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise PretrainedError(f"pretrained model name {name!r} is not a plain name")
    return root / f"{name}.npz", root / f"{name}.json"


def card(name: str, *, root: str | os.PathLike | None = None) -> dict[str, Any]:
    """The model card of ``name`` (the parsed ``NAME.json``)."""
    root = Path(root) if root is not None else WEIGHTS_DIR
    npz, meta = _paths(name, root)
    if not meta.is_file() or not npz.is_file():
        names = ", ".join(available()) if root == WEIGHTS_DIR else "(see the folder)"
        raise PretrainedError(f"no pretrained model {name!r} in {root} (shipped: {names or 'none'})")
    try:
        data = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PretrainedError(f"{meta}: unreadable model card ({type(e).__name__}: {e})") from None
    for key in ("sha256", "config", "step"):
        if key not in data:
            raise PretrainedError(f"{meta}: model card lacks {key!r}")
    return data


def _unflatten(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def _flatten(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for k, v in tree.items():
        path = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, path))
        else:
            out[path] = np.asarray(v)
    return out


def load(name: str, *, root: str | os.PathLike | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The shipped model ``name``: ``(variables, config)``.

    ``variables`` is ``{'params', 'batch_stats'}`` in float32 (feed it to
    :func:`sand_jax.features`); ``config`` is the training run's config (``n_dims``,
    ``strategies``, ``margins``, ...) with ``step`` and ``pretrained`` (the name) added.
    ``root`` reads another folder of packed models (default: the package's ``weights/``).

    Raises:
      PretrainedError: an unknown name, a missing or damaged file (its SHA-256 differs from the
        card's), non-finite values.
    """
    root = Path(root) if root is not None else WEIGHTS_DIR
    meta = card(name, root=root)
    digests = meta["sha256"]
    if not isinstance(digests, dict) or not digests:
        raise PretrainedError(f"{root / (name + '.json')}: 'sha256' must map each shard to its digest")
    flat: dict[str, np.ndarray] = {}
    for file, want in sorted(digests.items()):
        npz = root / file
        if not npz.is_file():
            raise PretrainedError(f"{npz}: missing shard of {name!r} (reinstall the package)")
        blob = npz.read_bytes()
        digest = hashlib.sha256(blob).hexdigest()
        if digest != want:
            raise PretrainedError(
                f"{npz}: SHA-256 {digest[:16]}... differs from its card's {str(want)[:16]}... "
                "(a damaged or replaced file; reinstall the package)"
            )
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                flat.update({k: z[k].astype(np.float32) for k in z.files})
        except (ValueError, OSError, KeyError) as e:
            raise PretrainedError(f"{npz}: unreadable weights ({type(e).__name__}: {e})") from None
    bad = next((k for k, v in flat.items() if not np.all(np.isfinite(v))), None)
    if bad is not None:
        raise PretrainedError(f"{npz}: {bad} holds non-finite values")
    variables = _unflatten(flat)
    if set(variables) != {"params", "batch_stats"}:
        raise PretrainedError(f"{npz}: expected params and batch_stats, found {sorted(variables)}")
    config = {**meta["config"], "step": int(meta["step"]), "pretrained": name}
    return variables, config


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A compressed ``.npz`` (readable by ``np.load``) whose bytes depend on the arrays only:
    fixed entry order and timestamps, so packing the same weights twice gives the same digest
    (``np.savez`` stamps every entry with the current time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            entry = io.BytesIO()
            np.lib.format.write_array(entry, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, entry.getvalue())
    return buf.getvalue()


def pack(
    variables: dict[str, Any],
    config: dict[str, Any],
    name: str,
    out_dir: str | os.PathLike,
    *,
    card_fields: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Writes ``variables`` (a trained network) as the shipped model ``name`` in ``out_dir``:
    ``NAME.npz`` (and ``NAME.1.npz``, ... beyond :data:`SHARD_BYTES`; params rounded to
    float16, batch-norm statistics float32) and ``NAME.json`` (the card: ``config`` without its
    step, ``step``, each shard's SHA-256 and ``card_fields``, e.g.
    the command, training time and held-out scores). Returns the card.

    Raises:
      PretrainedError: non-finite values, a parameter that float16 cannot hold (overflow), or
        existing files without ``overwrite``.
    """
    out = Path(out_dir)
    npz, meta = _paths(name, out)
    if not overwrite and (npz.exists() or meta.exists()):
        raise PretrainedError(f"{npz if npz.exists() else meta} exists (pass overwrite=True to replace it)")
    if set(variables) != {"params", "batch_stats"}:
        raise PretrainedError(f"variables must hold params and batch_stats; got {sorted(variables)}")
    flat = _flatten({k: variables[k] for k in ("params", "batch_stats")})
    arrays: dict[str, np.ndarray] = {}
    for path, value in flat.items():
        value = np.asarray(value, np.float32)
        if not np.all(np.isfinite(value)):
            raise PretrainedError(f"{path} holds non-finite values: nothing written")
        if path.startswith("params/"):
            rounded = value.astype(_PARAMS_DTYPE)
            if not np.all(np.isfinite(rounded)):
                raise PretrainedError(f"{path} exceeds float16's range: nothing written")
            arrays[path] = rounded
        else:
            arrays[path] = value
    blobs = {_shard_name(name, i): _npz_bytes(shard) for i, shard in enumerate(_shards(arrays))}
    stored = {k: v for k, v in config.items() if k not in ("step", "pretrained")}
    data = {
        "name": name,
        "sha256": {file: hashlib.sha256(blob).hexdigest() for file, blob in blobs.items()},
        "dtype": {"params": np.dtype(_PARAMS_DTYPE).name, "batch_stats": "float32"},
        "step": int(config.get("step", 0)),
        "config": stored,
        **(card_fields or {}),
    }
    out.mkdir(parents=True, exist_ok=True)
    # Each file is written atomically (sand_jax.atomic): a reader never sees half of one.
    payloads = [(out / file, blob) for file, blob in blobs.items()]
    payloads.append((meta, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode()))
    # Stale shards of an earlier, larger packing of the same name would never be read: remove them.
    for stale in out.glob(f"{name}.*.npz"):
        if stale.name not in blobs and overwrite:
            stale.unlink()
    for path, payload in payloads:
        write_bytes_atomic(path, payload)
    return data
