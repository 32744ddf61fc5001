"""Checkpoints: Orbax run directories written by training, and the published PyTorch weights.

Run directory layout (written by ``python -m train.main`` or :func:`save`)::

    RUN_DIR/
      config.json              the full training config (also saved in every checkpoint)
      metrics.jsonl            training logs (training only)
      checkpoints/<step>/      one Orbax checkpoint per saved step, items:
        state/                 {'variables': {'params', 'batch_stats'}, ...training state}
        config/                the config as JSON, with FORMAT_VERSION and n_dims
        checksums/             a BLAKE2 digest of every array of state/, by tree path
        data/                  the input pipeline's iterator state, one JSON file per
                               process (grain's checkpoint handler; training only)

Every checkpoint's config names the trainer that wrote it under ``kind`` (:data:`RUN_KINDS`:
``sand`` for ``train.main``, ``disparity``, ``posenet``); a config without one is read as
:func:`run_kind` says (older runs stay loadable). :func:`load` and :func:`load_state` check it
when asked, and :func:`write_step` refuses non-finite state (:class:`NonFiniteStateError`).

Orbax writes each step into a temporary folder and renames it when complete, so a run killed
mid-save leaves the previous checkpoints intact. The digests are of the arrays' values, not of
Orbax's files, so that a reader can verify just the part it restores: evaluation reads and
verifies only the variables, and flipped bytes anywhere in them are an error, never weights.
Every restored array must also be finite.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from sand_jax.network import POOL_BRANCHES, STAGES

FORMAT_VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"
ITEMS = ("state", "config", "checksums", "data")

Variables = dict[str, Any]


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the path or key."""


class NonFiniteStateError(CheckpointError):
    """A state holding NaN or inf that :func:`write_step` refused to save (the message names
    the first such leaf); trainers stop on it (exit status 3), as on a non-finite loss."""


class WrongKindError(CheckpointError):
    """A run of another trainer than the one asked for (:func:`check_kind`)."""


# The trainer that wrote a run, as its checkpoints' config names it under "kind".
RUN_KINDS = ("sand", "disparity", "posenet")
KIND_PROGRAMS = {"sand": "train.main", "disparity": "train.disparity", "posenet": "train.posenet"}


def run_kind(config: dict[str, Any]) -> str:
    """The kind of the run whose stored config is ``config``: its ``kind``, or for a config
    written before kinds were stamped, ``'disparity'`` when it names a head (``task`` and
    ``width``) and ``'sand'`` otherwise (PoseNet runs always carried theirs)."""
    kind = config.get("kind")
    if kind is None:
        return "disparity" if "task" in config and "width" in config else "sand"
    if kind not in RUN_KINDS:
        raise CheckpointError(f"unknown run kind {kind!r} (known: {', '.join(RUN_KINDS)})")
    return kind


def check_kind(config: dict[str, Any], kind: str, where: str) -> None:
    """Raises :class:`CheckpointError` unless the run of ``config`` is of ``kind``."""
    if kind not in RUN_KINDS:
        raise ValueError(f"kind must be one of {RUN_KINDS}; got {kind!r}")
    actual = run_kind(config)
    if actual != kind:
        raise WrongKindError(f"{where}: a {KIND_PROGRAMS[actual]} run, not a {KIND_PROGRAMS[kind]} run")


# --------------------------------------------------------------------------------------------
# Orbax run directories


def manager(
    run_dir: str | os.PathLike, *, keep: int | None = 3, read_only: bool = False
) -> ocp.CheckpointManager:
    """The Orbax ``CheckpointManager`` of a run directory (keeps the latest ``keep`` steps)."""
    # Reading uses a manager without a preservation policy (which keeps everything) rather
    # than Orbax's read_only mode, which only adds warnings.
    policy = None
    if keep is not None and not read_only:
        policy = ocp.checkpoint_managers.LatestN(n=int(keep))
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policy, create=not read_only, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(
        Path(run_dir).absolute() / CHECKPOINT_SUBDIR,
        options=options,
        item_names=ITEMS,
    )


def _one_line(e: BaseException, limit: int = 240) -> str:
    """The first line of an exception, shortened: Orbax and TensorStore errors can carry
    kilobytes of spec dumps that bury the reason."""
    seen = {id(e)}
    while (inner := e.__cause__ or e.__context__) is not None and id(inner) not in seen:
        seen.add(id(inner))  # the innermost error names the damaged file or array
        e = inner
    text = (str(e).strip().splitlines() or [""])[0].split(" See full TensorStore details")[0]
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}"


def _quiet_closed_loop_errors() -> None:
    """After a failed restore, TensorStore's reads still in flight complete into the event loop
    Orbax has closed, and each prints an unraisable ``RuntimeError: Event loop is closed``
    traceback (dozens, at exit). They carry nothing the one-line error does not; this drops
    exactly those and passes every other unraisable error on."""
    previous = sys.unraisablehook
    if getattr(previous, "_sand_jax_filter", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        previous(unraisable)

    hook._sand_jax_filter = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _restore_failed(where: str, what: str, e: BaseException) -> CheckpointError:
    _quiet_closed_loop_errors()
    return CheckpointError(f"{where}: cannot restore {what} ({_one_line(e)})")


def _host_array(x: Any) -> np.ndarray:
    """A leaf as a host array (a replicated global array of several hosts: this host's copy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        x = x.addressable_data(0)
    return np.asarray(x)


def _leaves(tree: Any) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(p, simple=True, separator="/"), leaf)
            for p, leaf in jax.tree_util.tree_leaves_with_path(tree)]


def _digest(value: np.ndarray) -> str:
    value = np.ascontiguousarray(value)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{value.dtype.str}{value.shape}".encode())
    h.update(value.tobytes())
    return h.hexdigest()


def tree_checksums(tree: Any) -> dict[str, str]:
    """``{tree path ('variables/params/final/kernel'): BLAKE2b-128 hex digest}`` of every array
    leaf of ``tree`` (its dtype, shape and bytes)."""
    return {path: _digest(_host_array(leaf)) for path, leaf in _leaves(tree)}


def first_non_finite(tree: Any) -> str | None:
    """The '/'-joined path (as in :func:`tree_checksums`) of the first float leaf of ``tree``
    holding NaN or inf, else None: what :func:`verify_tree` would refuse on reading it back."""
    for path, leaf in _leaves(tree):
        value = _host_array(leaf)
        if np.issubdtype(value.dtype, np.inexact) and not np.all(np.isfinite(value)):
            return path
    return None


def verify_tree(tree: Any, checksums: dict[str, str] | None, where: str, *, prefix: str = "") -> None:
    """Raises :class:`CheckpointError` unless every array of ``tree`` (found under ``prefix/``
    in the saved tree) is finite (floats) and matches its saved digest (``checksums`` None:
    a checkpoint written before digests existed, checked for finiteness only)."""
    for path, leaf in _leaves(tree):
        full = f"{prefix}/{path}" if prefix else path
        value = _host_array(leaf)
        if checksums is not None:
            want = checksums.get(full)
            if want is None:
                raise CheckpointError(f"{where}: {full} has no saved checksum; the checkpoint is incomplete")
            if _digest(value) != want:
                raise CheckpointError(
                    f"{where}: {full} does not match its saved checksum; the checkpoint is corrupt"
                )
        if np.issubdtype(value.dtype, np.inexact) and not np.all(np.isfinite(value)):
            raise CheckpointError(f"{where}: {full} holds non-finite values (NaN or inf)")


def checkpoint_config(
    config: dict[str, Any], variables: Variables | None, *, kind: str | None = None
) -> dict[str, Any]:
    """The config as stored with a checkpoint: marked with the format version, n_dims (0 for
    ``variables`` None: a run without a SAND branch) and the run's ``kind`` (the argument, else
    the config's own ``kind``, else ``'sand'``: ``train.main``'s runs)."""
    kind = kind or config.get("kind") or "sand"
    if kind not in RUN_KINDS:
        raise ValueError(f"kind must be one of {RUN_KINDS}; got {kind!r}")
    n_dims = 0
    if variables is not None:
        try:
            n_dims = int(variables["params"]["final"]["kernel"].shape[-1])
        except (KeyError, TypeError, AttributeError, IndexError):
            raise CheckpointError(
                "variables: not SAND network variables (no params['final']['kernel'] to read "
                "n_dims from)"
            ) from None
    # "checksummed" tells a reader that a step without checksums/ is incomplete, not older.
    return {**config, "kind": kind, "format_version": FORMAT_VERSION, "n_dims": n_dims, "checksummed": True}


def save(
    run_dir: str | os.PathLike,
    variables: Variables,
    config: dict[str, Any],
    step: int,
) -> Path:
    """Saves ``variables`` (no optimiser state) as step ``step`` of ``run_dir``.

    For exporting and tests; training saves its full state through :func:`manager`. Refuses to
    replace an existing step (nothing a user saved is overwritten).

    Returns:
      The checkpoint's folder.
    """
    # Everything is checked before the manager creates RUN_DIR/checkpoints/.
    stored_config = checkpoint_config(config, variables)
    tree = {"variables": jax.tree.map(np.asarray, variables)}
    verify_tree(tree, None, f"{run_dir}: refusing to save step {step}")  # finite weights only
    mngr = manager(run_dir, keep=None)
    try:
        if step in mngr.all_steps():
            raise CheckpointError(f"{run_dir}: step {step} already exists; refusing to overwrite it")
        write_step(mngr, step, tree, stored_config)
    finally:
        mngr.close()
    return Path(run_dir).absolute() / CHECKPOINT_SUBDIR / str(step)


def write_step(
    mngr: ocp.CheckpointManager, step: int, state: Any, stored_config: dict[str, Any],
    data_state: dict[str, Any] | None = None,
) -> None:
    """Writes one step (``state`` pytree + the :func:`checkpoint_config`) and waits for it.

    Raises :class:`NonFiniteStateError` (nothing written) when a float leaf of ``state`` holds
    NaN or inf: a finite loss does not mean a finite state (a batch norm's running variance can
    overflow while its normalised output, ``x / sqrt(inf) = 0``, keeps the loss finite), and
    such a step could never be read back (:func:`verify_tree`).

    ``data_state``: this process's input-pipeline iterator state
    (:meth:`sand_jax.data.pipeline.Pipeline.get_state`), saved in ``data/`` through grain's
    Orbax handler: every process writes its own file (the others' items are process 0's)."""
    bad = first_non_finite(state)
    if bad is not None:
        raise NonFiniteStateError(
            f"non-finite values (NaN or inf) in {bad} at step {step}; refusing to save the state"
        )
    items = dict(
        state=ocp.args.StandardSave(state),
        config=ocp.args.JsonSave(stored_config),
        checksums=ocp.args.JsonSave(tree_checksums(state)),
    )
    if data_state is not None:
        import grain

        from sand_jax.data.pipeline import IteratorState

        items["data"] = grain.checkpoint.CheckpointSave(IteratorState(data_state))
    mngr.save(step, args=ocp.args.Composite(**items))
    mngr.wait_until_finished()


def read_data_state(mngr: ocp.CheckpointManager, step: int) -> dict[str, Any] | None:
    """This process's input-pipeline state saved with ``step`` (None when the step has none:
    written by :func:`save`, or before pipelines saved theirs). Raises
    :class:`CheckpointError` when it is there but unreadable."""
    where = f"{mngr.directory}/{step}"
    if not (Path(mngr.directory) / str(step) / "data").is_dir():
        return None
    import grain

    from sand_jax.data.pipeline import IteratorState

    try:
        restored = mngr.restore(
            step, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(IteratorState()))
        )["data"]
    except Exception as e:  # a missing process file, bad JSON
        raise CheckpointError(f"{where}: cannot restore the data iterator state ({_one_line(e)})") from None
    if not isinstance(restored.value, dict):
        raise CheckpointError(f"{where}: the data iterator state is not a JSON object")
    return restored.value


def read_step(mngr: ocp.CheckpointManager, step: int, abstract_state: Any) -> Any:
    """Restores the ``state`` pytree of one step written by :func:`write_step`, into the
    shapes, dtypes and shardings of ``abstract_state`` (e.g. ``jax.eval_shape`` of the
    initial state with ``sharding=`` set on every leaf): nothing is materialised twice.

    Raises :class:`CheckpointError` (one line) when the step cannot be read, or any array
    differs from its saved checksum or is non-finite."""
    where = f"{mngr.directory}/{step}"
    config = _read_config(mngr, step, where)  # a resumed run must be loadable for evaluation too
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state)))
    except Exception as e:  # TensorStore and Orbax raise many types for damaged files
        raise _restore_failed(where, "the state", e) from None
    verify_tree(restored["state"], _read_checksums(mngr, step, where, config), where)
    return restored["state"]


def _read_config(mngr: ocp.CheckpointManager, step: int, where: str) -> dict[str, Any]:
    try:
        config = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    except Exception as e:  # Orbax raises many types for unreadable metadata
        raise CheckpointError(f"{where}: cannot read its config ({_one_line(e)})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{where}: its config is not a JSON object")
    return config


def _read_checksums(
    mngr: ocp.CheckpointManager, step: int, where: str, config: dict[str, Any]
) -> dict[str, str] | None:
    """The step's digests; None for a step written before they existed (no checksums/ and no
    ``checksummed`` mark in its config)."""
    if not (Path(mngr.directory) / str(step) / "checksums").is_dir():
        if config.get("checksummed"):
            raise CheckpointError(f"{where}: its checksums are missing; the checkpoint is incomplete")
        return None
    try:
        sums = mngr.restore(step, args=ocp.args.Composite(checksums=ocp.args.JsonRestore()))["checksums"]
    except Exception as e:
        raise CheckpointError(f"{where}: cannot read its checksums ({_one_line(e)})") from None
    if not isinstance(sums, dict) or not all(isinstance(v, str) for v in sums.values()):
        raise CheckpointError(f"{where}: its checksums are not a {{path: digest}} table")
    return sums


def _resolve(path: str | os.PathLike, step: int | None) -> tuple[Path, int]:
    """(run_dir, step) for a run directory, its checkpoints/ folder or one step folder."""
    path = Path(path).absolute()
    if not path.exists():
        raise CheckpointError(f"{path}: no such run directory or checkpoint")
    if path.is_dir() and re.fullmatch(r"\d+", path.name) and path.parent.name == CHECKPOINT_SUBDIR:
        if step is not None and step != int(path.name):
            raise CheckpointError(f"{path} is step {path.name}, not the requested step {step}")
        return path.parent.parent, int(path.name)
    if path.name == CHECKPOINT_SUBDIR:
        path = path.parent
    if not (path / CHECKPOINT_SUBDIR).is_dir():
        raise CheckpointError(
            f"{path}: not a run directory (no {CHECKPOINT_SUBDIR}/ folder) or checkpoint step folder"
        )
    mngr = manager(path, read_only=True)
    try:
        steps = mngr.all_steps()
    finally:
        mngr.close()
    if not steps:
        raise CheckpointError(f"{path}: the run has no complete checkpoint yet")
    if step is None:
        return path, max(steps)
    if step not in steps:
        raise CheckpointError(f"{path}: no checkpoint for step {step}; saved steps: {sorted(steps)}")
    return path, int(step)


def load(
    path: str | os.PathLike, step: int | None = None, kind: str | None = None
) -> tuple[Variables, dict[str, Any]]:
    """Loads the variables and config of a training run.

    Args:
      path: a run directory (its latest checkpoint, or ``step``), its ``checkpoints/`` folder,
        or one checkpoint folder ``RUN/checkpoints/<step>``.
      step: a saved step; default the latest.
      kind: when given, the run must be of this kind (:data:`RUN_KINDS`, :func:`run_kind`).

    Returns:
      ``(variables, config)``: ``{'params', 'batch_stats'}`` as JAX arrays, and the config dict
      (with ``step`` set to the loaded step).
    """
    state, config = load_state(path, step, kind=kind, keys=("variables",))
    run_dir = config["run_dir"]
    if not isinstance(state.get("variables"), dict):
        raise CheckpointError(f"{run_dir}: step {config['step']} holds no 'variables'")
    missing = [k for k in ("params", "batch_stats") if k not in state["variables"]]
    if missing:
        raise CheckpointError(
            f"{run_dir}: the variables of step {config['step']} have no {' or '.join(map(repr, missing))}"
        )
    variables = state["variables"]
    config = {k: v for k, v in config.items() if k != "run_dir"}
    return {"params": variables["params"], "batch_stats": variables["batch_stats"]}, config


def load_state(
    path: str | os.PathLike,
    step: int | None = None,
    *,
    kind: str | None = None,
    keys: tuple[str, ...] = ("variables",),
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The one reader of every trainer's runs: the top-level ``keys`` of a step's state that it
    holds (e.g. ``('variables', 'head', 'reference')``; absent ones are left out, so a PoseNet
    run on raw images has no ``'variables'``), each array verified against its digest, as JAX
    arrays, and the step's config (with ``step`` and the resolved ``run_dir``).

    Args:
      path, step: as for :func:`load`.
      kind: when given, the run must be of this kind (else :class:`CheckpointError`
        ``'... a train.main run, not a train.disparity run'``).
      keys: the state's top-level entries to read (only these are read from disk: a damaged
        optimiser state does not stop evaluation).
    """
    asked_latest = step is None and not re.fullmatch(r"\d+", Path(path).name)
    run_dir, step = _resolve(path, step)
    mngr = manager(run_dir, read_only=True)
    try:
        state, config = _restore(mngr, run_dir, step, tuple(keys), kind)
    except CheckpointError as e:
        others = sorted(s for s in mngr.all_steps() if s != step)
        if asked_latest and others and not isinstance(e, WrongKindError):  # say how to reach the older steps
            raise CheckpointError(
                f"{e}; earlier saved steps: {others} (load one with step= or RUN/checkpoints/<step>)"
            ) from None
        raise
    finally:
        mngr.close()
    state = jax.tree.map(jax.numpy.asarray, state)
    return state, {**config, "step": step, "run_dir": str(run_dir)}


def _restore(
    mngr: ocp.CheckpointManager, run_dir: Path, step: int, keys: tuple[str, ...], kind: str | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(``{key: subtree}``, config) of one step: the config's format version (and kind) are
    checked first; then only the state's ``keys`` are read and verified against their
    checksums."""
    where = f"{run_dir}: step {step}"
    config = _read_config(mngr, step, where)
    version = config.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{run_dir}: checkpoint format version {version!r}, this sand-jax reads version "
            f"{FORMAT_VERSION}"
        )
    if kind is not None:
        check_kind(config, kind, str(run_dir))
    state_dir = Path(mngr.directory) / str(step) / "state"
    try:
        handler = ocp.PyTreeCheckpointHandler()
        tree = handler.metadata(state_dir).tree
        if not isinstance(tree, dict):
            raise CheckpointError(f"{where} holds no state tree")
        wanted = {k: tree[k] for k in keys if k in tree}
        if not wanted:
            raise CheckpointError(f"{where} holds no {' or '.join(map(repr, keys))}")
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), wanted)
        with ocp.Checkpointer(handler) as reader:
            state = reader.restore(
                state_dir,
                args=ocp.args.PyTreeRestore(item=wanted, restore_args=restore_args, partial_restore=True),
            )
    except CheckpointError:
        raise
    except Exception as e:
        raise _restore_failed(where, f"its {'/'.join(keys)}", e) from None
    checksums = _read_checksums(mngr, step, where, config)
    for key in wanted:
        verify_tree(state[key], checksums, where, prefix=key)
    return state, config


# --------------------------------------------------------------------------------------------
# The published PyTorch checkpoints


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
    from sand_jax._api import init  # deferred: sand_jax/__init__ imports this module first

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
