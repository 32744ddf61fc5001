"""Checkpoints: Orbax run directories written by training (the published PyTorch weights are
read by :mod:`sand_jax.torch_weights`; :func:`load_torch` is re-exported here).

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
``sand`` for ``train.main``, ``disparity``, ``posenet``) and carries the ``checksummed`` mark;
a config without either is refused. :func:`load` and :func:`load_state` check the kind when
asked, and :func:`write_step` refuses non-finite state (:class:`NonFiniteStateError`).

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
import grain
import orbax.checkpoint as ocp

from sand_jax._errors import CheckpointError
from sand_jax._errors import one_line as _one_line
from sand_jax.data.pipeline import IteratorState
# The PyTorch importer lives in its own module; its names stay importable from here.
from sand_jax.torch_weights import load_torch, torch_key_map, variables_from_state_dict  # noqa: F401

FORMAT_VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"
ITEMS = ("state", "config", "checksums", "data")

Variables = dict[str, Any]


class NonFiniteStateError(CheckpointError):
    """A state holding NaN or inf that :func:`write_step` refused to save; trainers stop on it
    (exit status 3), as on a non-finite loss.

    Attributes:
      leaf: the first such leaf's tree path (``'head/batch_stats/var'``).
      step: the step that was not saved.
      problem: what is wrong, without the refusal (``'non-finite values (NaN or inf) in LEAF
        at step STEP'``), for a caller that words its own consequence (the fine-tuning loop's
        "stopped without saving it").
    """

    def __init__(self, leaf: str, step: int):
        self.leaf, self.step = leaf, int(step)
        self.problem = f"non-finite values (NaN or inf) in {leaf} at step {self.step}"
        super().__init__(f"{self.problem}; refusing to save the state")


class WrongKindError(CheckpointError):
    """A run of another trainer than the one asked for (:func:`check_kind`)."""


# What a run trained, as its checkpoints' config names it under "kind" (the trainers that write
# each kind are train/'s business: train.rundir.KIND_PROGRAMS).
RUN_KINDS = ("sand", "disparity", "posenet")
KIND_NAMES = {"sand": "SAND network", "disparity": "disparity or segmentation head", "posenet": "PoseNet"}


def run_kind(config: dict[str, Any]) -> str:
    """The kind of the run whose stored config is ``config`` (its ``kind``)."""
    kind = config.get("kind")
    if kind is None:
        raise CheckpointError(f"the config names no run kind (known: {', '.join(RUN_KINDS)})")
    if kind not in RUN_KINDS:
        raise CheckpointError(f"unknown run kind {kind!r} (known: {', '.join(RUN_KINDS)})")
    return kind


def check_kind(config: dict[str, Any], kind: str | None, where: str) -> None:
    """Raises :class:`CheckpointError` unless the run of ``config`` is of ``kind`` (None: of any
    known kind), the message led by ``where``."""
    if kind is not None and kind not in RUN_KINDS:
        raise ValueError(f"kind must be one of {RUN_KINDS}; got {kind!r}")
    try:
        actual = run_kind(config)
    except CheckpointError as e:
        raise CheckpointError(f"{where}: {e}") from None
    if kind is not None and actual != kind:
        raise WrongKindError(f"{where}: a {KIND_NAMES[actual]} run (kind {actual!r}), not a "
                             f"{KIND_NAMES[kind]} run (kind {kind!r})")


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
    in the saved tree) is finite (floats) and matches its saved digest (``checksums`` None: a
    tree about to be saved, checked for finiteness only)."""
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
    # "checksummed" tells a reader that a step without checksums/ is incomplete.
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
        raise NonFiniteStateError(bad, step)
    items = dict(
        state=ocp.args.StandardSave(state),
        config=ocp.args.JsonSave(stored_config),
        checksums=ocp.args.JsonSave(tree_checksums(state)),
    )
    if data_state is not None:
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
) -> dict[str, str]:
    """The step's digests (every step has them: its config carries the ``checksummed`` mark)."""
    if not config.get("checksummed"):
        raise CheckpointError(f"{where}: its config has no checksummed mark (not a checkpoint this "
                              "sand-jax writes)")
    if not (Path(mngr.directory) / str(step) / "checksums").is_dir():
        raise CheckpointError(f"{where}: its checksums are missing; the checkpoint is incomplete")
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
        ``'... a SAND network run (kind 'sand'), not a disparity or segmentation head run (kind
        'disparity')'``).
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
