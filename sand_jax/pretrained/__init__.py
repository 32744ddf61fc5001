"""Pretrained SAND weights shipped inside the package, and the packer that makes them.

``variables, config = sand_jax.pretrained.load("32D-GL")`` returns the variables pytree
``{'params', 'batch_stats'}`` (float32) and the training run's config; the MODEL string
``pretrained:32D-GL`` names the same network to every command that takes a model (the eval
scripts, ``describe``, ``export``, the trainers' ``--features``; :mod:`sand_jax.models`).

Each model lives in this package's folder ``sand_jax/pretrained/``: its arrays in one or more
``.npz`` shards of at most :data:`SHARD_BYTES` (the parameters in float16, the batch-norm
statistics in float32, since running variances can exceed float16's range) and ``NAME.json``,
its card: the SHA-256 of every shard (checked on every load), every array's path and shape
(``leaves``: the loaded tree must be exactly that), the run's config and step, the command
that regenerates it, the training time and the held-out scores (``docs/pretrained.md`` tells
its story). :func:`pack` writes both from a training run.

Shards are named ``NAME.<k>.<digest>.npz`` (``k`` its index, ``digest`` the first 16 hex
digits of its SHA-256; the shipped 32D-GL keeps the older ``NAME.npz``, ``NAME.1.npz``), so a
new packing never writes over the files the old card names: the card is replaced last, in one
rename, and a packing that fails at any point leaves the old model whole.

What a card may name is checked before anything is read (docs/reliability.md): a JSON object
with ``sha256`` (shard file -> 64 hex digits), ``config`` (an object) and ``step`` (a
non-negative integer); shard names of this model only, plain files in its folder (never
``../x.npz``, another model's shard or a link out of the folder).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sand_jax.atomic import check_folder, write_bytes_atomic

__all__ = ["PretrainedError", "WEIGHTS_DIR", "available", "card", "check_destination", "load", "pack"]

WEIGHTS_DIR = Path(__file__).parent
_PARAMS_DTYPE = np.float16
# Each shard's raw size bound: a compressed shard stays below 5 MB (no large files in the tree).
SHARD_BYTES = 4_000_000


class PretrainedError(ValueError):
    """An unknown model name, or shipped files that are missing, damaged or inconsistent (the
    message is one line and names the file)."""


def available() -> tuple[str, ...]:
    """The names of the shipped models (sorted), e.g. ``('32D-GL', '32D-stereo')``."""
    if not WEIGHTS_DIR.is_dir():
        return ()
    return tuple(sorted(p.stem for p in WEIGHTS_DIR.glob("*.json") if p.is_file() and _is_plain(p.stem)))


def _is_plain(name: Any) -> bool:
    return isinstance(name, str) and bool(name) and "/" not in name and "\\" not in name and not name.startswith(".")


def _shard_name(name: str, index: int, digest: str) -> str:
    return f"{name}.{index}.{digest[:16]}.npz"


def _shard_pattern(name: str) -> re.Pattern:
    """The shard file names of model ``name``: ``NAME.<k>.<16 hex>.npz`` and the older
    ``NAME.npz``, ``NAME.<k>.npz``."""
    return re.compile(re.escape(name) + r"(?:\.[0-9]+)?(?:\.[0-9a-f]{16})?\.npz", re.ASCII)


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


def _paths(name: str, root: Path) -> Path:
    if not _is_plain(name):
        raise PretrainedError(f"pretrained model name {name!r} is not a plain name")
    return root / f"{name}.json"


_HEX64 = re.compile(r"[0-9a-f]{64}", re.ASCII)
_SHAPE = re.compile(r"(?:[0-9]+(?:x[0-9]+)*)?", re.ASCII)


def _check_card(data: Any, meta: Path, name: str) -> dict[str, Any]:
    """``data`` (a parsed card) checked field by field before anything it names is read."""
    if not isinstance(data, dict):
        raise PretrainedError(f"{meta}: a model card must be a JSON object, not a {type(data).__name__}")
    for key in ("sha256", "config", "step"):
        if key not in data:
            raise PretrainedError(f"{meta}: model card lacks {key!r}")
    digests, config, step = data["sha256"], data["config"], data["step"]
    if not isinstance(digests, dict) or not digests:
        raise PretrainedError(f"{meta}: 'sha256' must map each shard file to its digest")
    pattern = _shard_pattern(name)
    for file, digest in digests.items():
        if not pattern.fullmatch(file):
            raise PretrainedError(f"{meta}: shard {file!r} is not a shard name of {name!r} "
                                  f"({name}.<k>.<digest>.npz in the card's folder)")
        if not isinstance(digest, str) or not _HEX64.fullmatch(digest):
            raise PretrainedError(f"{meta}: the SHA-256 of {file} must be 64 lowercase hex digits, got {digest!r}")
        named = file.split(".")[-2]
        if len(named) == 16 and re.fullmatch(r"[0-9a-f]{16}", named) and not digest.startswith(named):
            raise PretrainedError(f"{meta}: shard {file} names the digest {named}, the card {digest[:16]}...")
    if not isinstance(config, dict):
        raise PretrainedError(f"{meta}: 'config' must be a JSON object, not a {type(config).__name__}")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise PretrainedError(f"{meta}: 'step' must be a non-negative integer, got {step!r}")
    strategies = config.get("strategies", [])
    if not isinstance(strategies, list) or not all(isinstance(x, str) for x in strategies):
        raise PretrainedError(f"{meta}: config 'strategies' must be a list of names, got {strategies!r}")
    leaves = data.get("leaves")
    if leaves is not None and not (
        isinstance(leaves, dict) and leaves
        and all(isinstance(k, str) and isinstance(v, str) and _SHAPE.fullmatch(v) for k, v in leaves.items())
    ):
        raise PretrainedError(f"{meta}: 'leaves' must map each array's path to its shape, e.g. '3x3x3x32'")
    return data


def card(name: str, *, root: str | os.PathLike | None = None) -> dict[str, Any]:
    """The model card of ``name`` (the parsed ``NAME.json``), its fields checked
    (:class:`PretrainedError` naming the file and the field)."""
    root = Path(root) if root is not None else WEIGHTS_DIR
    meta = _paths(name, root)
    if not meta.is_file():
        names = ", ".join(available()) if root == WEIGHTS_DIR else "(see the folder)"
        raise PretrainedError(f"no pretrained model {name!r} in {root} (shipped: {names or 'none'})")
    try:
        data = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise PretrainedError(f"{meta}: unreadable model card ({type(e).__name__}: {e})") from None
    return _check_card(data, meta, name)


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


def _expected_leaves(meta: dict[str, Any], flat: dict[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    """Every array path and shape the model must hold: the card's ``leaves``, or (a card of an
    older packer) those of the SAND network with the descriptor size of the shards' final layer
    (and its input standardisation layer where the shards hold part of it)."""
    if meta.get("leaves") is not None:
        return {k: _parse_shape(v) for k, v in meta["leaves"].items()}
    final = flat.get("params/final/kernel")
    n_dims = int(final.shape[-1]) if final is not None and final.ndim == 4 and final.shape[-1] >= 1 else 0
    if not n_dims:
        return {"params/final/kernel": (1, 1, 0, 0)}  # the final layer itself is missing or malformed
    # Imported here: a card that lists its leaves (every card pack writes) needs neither.
    import jax

    from sand_jax._api import init

    standardizes = "params/input_norm/scale" in flat  # the layer's arrays are expected together
    shapes = jax.eval_shape(lambda: init(jax.random.key(0), n_dims, standardize_input=standardizes))  # shapes only
    return {"/".join(str(k.key) for k in path): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]}


def _shape_text(shape: tuple[int, ...]) -> str:
    """A card's shape: ``(3, 3, 3, 32)`` -> ``'3x3x3x32'`` (``''``: a scalar)."""
    return "x".join(str(int(d)) for d in shape)


def _parse_shape(text: str) -> tuple[int, ...]:
    return tuple(int(d) for d in text.split("x")) if text else ()


def load(name: str, *, root: str | os.PathLike | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The shipped model ``name``: ``(variables, config)``.

    ``variables`` is ``{'params', 'batch_stats'}`` in float32 (feed it to
    :func:`sand_jax.features`); ``config`` is the training run's config (``n_dims``,
    ``strategies``, ``margins``, ...) with ``step`` and ``pretrained`` (the name) added.
    ``root`` reads another folder of packed models (default: the package's ``weights/``).

    Raises:
      PretrainedError: an unknown name; a card that is not an object of the right fields, or
        that names a file outside the model's shards; a missing or damaged shard (its SHA-256
        differs from the card's); non-finite values; arrays missing, extra or of another shape
        than the card's ``leaves`` (a card listing some of the shards only).
    """
    root = Path(root) if root is not None else WEIGHTS_DIR
    meta = card(name, root=root)
    card_path = _paths(name, root)
    folder = root.resolve()
    flat: dict[str, np.ndarray] = {}
    where: dict[str, str] = {}
    for file, want in sorted(meta["sha256"].items()):
        npz = root / file
        if npz.resolve().parent != folder:  # a link out of the folder
            raise PretrainedError(f"{card_path}: shard {file} leads out of {root} (to {npz.resolve()})")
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
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError, KeyError, EOFError, zipfile.BadZipFile, NotImplementedError) as e:
            raise PretrainedError(f"{npz}: unreadable weights ({type(e).__name__}: {e})") from None
        for key, value in arrays.items():
            if key in flat:
                raise PretrainedError(f"{npz}: {key} is also in {where[key]}")
            if not np.issubdtype(value.dtype, np.floating):
                raise PretrainedError(f"{npz}: {key} is {value.dtype}, not floating point")
            flat[key], where[key] = value.astype(np.float32), file
        bad = next((k for k in arrays if not np.all(np.isfinite(flat[k]))), None)
        if bad is not None:
            raise PretrainedError(f"{npz}: {bad} holds non-finite values")
    expected = _expected_leaves(meta, flat)
    missing = sorted(set(expected) - set(flat))
    extra = sorted(set(flat) - set(expected))
    if missing or extra:
        what = (f"lack {len(missing)} of its {len(expected)} arrays (e.g. {missing[0]})" if missing
                else f"hold {len(extra)} arrays it does not list (e.g. {extra[0]} in {where[extra[0]]})")
        raise PretrainedError(f"{card_path}: the shards it lists ({', '.join(sorted(meta['sha256']))}) {what}")
    shape = next((k for k in sorted(expected) if tuple(flat[k].shape) != tuple(expected[k])), None)
    if shape is not None:
        raise PretrainedError(f"{root / where[shape]}: {shape} has shape {flat[shape].shape}, "
                              f"the card's {tuple(expected[shape])}")
    variables = _unflatten(flat)
    if set(variables) != {"params", "batch_stats"}:
        raise PretrainedError(f"{card_path}: expected params and batch_stats, found {sorted(variables)}")
    config = {**meta["config"], "step": meta["step"], "pretrained": name}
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


def check_destination(
    name: str, out_dir: str | os.PathLike, *, overwrite: bool = False, shards: tuple[str, ...] = ()
) -> None:
    """Refuses (:class:`PretrainedError`, one line) what :func:`pack` could not write, before
    anything is: a name that is not plain, an ``out_dir`` that cannot be a folder (a file,
    under a file, not writable), a card or ``shards`` path that is a folder, and an existing
    card (or shard) without ``overwrite``."""
    out = Path(out_dir)
    meta = _paths(name, out)
    check_folder(out, PretrainedError, file="{path}: exists and is not a folder: nothing written",
                 under_file="{path}: cannot be created: {where} is a file: nothing written",
                 read_only="{path}: cannot be written: {where} is not writable: nothing written")
    paths = [meta, *(out / f for f in shards)]
    for path in paths:
        if path.is_dir() or (path.is_symlink() and not path.exists()):
            raise PretrainedError(f"{path}: a folder (or a broken link) where a file is to be written: nothing written")
    if not overwrite:
        taken = next((p for p in paths if p.exists()), None)
        if taken is not None:
            raise PretrainedError(f"{taken} exists (pass overwrite=True to replace it)")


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
    its shards ``NAME.<k>.<digest>.npz`` (more than one beyond :data:`SHARD_BYTES`; params
    rounded to float16, batch-norm statistics float32) and ``NAME.json`` (the card: ``config``
    without its step, ``step``, each shard's SHA-256, every array's shape under ``leaves`` and
    ``card_fields``, e.g. the command, training time and held-out scores). Returns the card.

    The set is replaced as a whole: every destination is checked first; the new shards are
    written under names the old card does not use, the card last (one rename), then the old
    card's other shards are removed. A failure at any point (a full disk, a card path that is a
    folder) leaves the old model loading as before.

    Raises:
      PretrainedError: non-finite values, a parameter that float16 cannot hold (overflow), a
        destination that cannot be written, or existing files without ``overwrite``; nothing
        is written then.
    """
    out = Path(out_dir)
    meta = _paths(name, out)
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
    blobs: dict[str, bytes] = {}
    for i, shard in enumerate(_shards(arrays)):
        blob = _npz_bytes(shard)
        blobs[_shard_name(name, i, hashlib.sha256(blob).hexdigest())] = blob
    check_destination(name, out, overwrite=overwrite, shards=tuple(blobs))
    old_shards: list[str] = []
    if meta.is_file():  # the files the old card names, removed once the new card is in place
        try:
            old_shards = list(card(name, root=out)["sha256"])
        except PretrainedError:
            old_shards = []  # a damaged old card: its shards are left where they are
    stored = {k: v for k, v in config.items() if k not in ("step", "pretrained")}
    data = {
        "name": name,
        "sha256": {file: hashlib.sha256(blob).hexdigest() for file, blob in blobs.items()},
        "dtype": {"params": np.dtype(_PARAMS_DTYPE).name, "batch_stats": "float32"},
        "leaves": {k: _shape_text(v.shape) for k, v in sorted(arrays.items())},
        "step": int(config.get("step", 0)),
        "config": stored,
        **(card_fields or {}),
    }
    text = json.dumps(data, indent=2, sort_keys=True) + "\n"  # before any write: a card that cannot be JSON
    # Each file atomically (sand_jax.atomic); the shards' names are new unless their bytes are
    # the same, so until the card's rename the old card and its shards stay as they were.
    payloads = [(out / file, blob) for file, blob in blobs.items()] + [(meta, text.encode())]
    written: list[Path] = []
    target = out
    try:
        out.mkdir(parents=True, exist_ok=True)
        for target, payload in payloads:
            existed = target.exists()
            write_bytes_atomic(target, payload)
            if not existed:
                written.append(target)
    except OSError as e:
        for path in written:  # the new shards no card names (the card is the last write)
            with contextlib.suppress(OSError):
                path.unlink()
        raise PretrainedError(f"{target}: cannot be written ({e.strerror or e}); "
                              "the model that was there before is unchanged") from None
    for file in old_shards:
        if file not in blobs and _shard_pattern(name).fullmatch(file):
            with contextlib.suppress(OSError):  # a stale shard left behind costs space only
                (out / file).unlink()
    return data
