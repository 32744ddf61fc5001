"""What the three trainers (``train.main``, ``train.disparity``, ``train.posenet``) share about
their run directory and their command line: the workdir check before any work
(:func:`check_workdir`), the config file that makes a rerun a resume (and names the run's kind,
so no trainer adopts another's run), the resume from the newest intact checkpoint
(:func:`restore_run`) with ``metrics.jsonl`` trimmed to it (:func:`trim_metrics`), and the exit
codes (0 done, 2 bad settings, data or checkpoints, 3 a non-finite loss or state)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sand_jax.atomic import check_folder, write_text_atomic
from sand_jax import checkpoint as ckpt
from sand_jax.checkpoint import NonFiniteStateError
from sand_jax.cli import run_main
from sand_jax.models import absolute_spec
from train.config_base import ConfigError, dataclass_from_json, dataclass_to_json

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"


class TrainingError(RuntimeError):
    """The run cannot go on (for instance a non-finite loss); the message names the step."""


# The program that writes each run kind, for the refusals that tell a user which one to use.
KIND_PROGRAMS = {"sand": "train.main", "disparity": "train.disparity", "posenet": "train.posenet"}


def prepare_workdir(config: Any, workdir: Path, *, what: str = "a sand-jax training config", kind: str = "sand") -> bool:
    """Creates or checks the run directory of the config dataclass ``config``; returns True when
    it resumes an existing run.

    ``config.json`` holds the config and the run's ``kind`` (:data:`sand_jax.checkpoint.RUN_KINDS`:
    ``'sand'`` for ``train.main``). A non-empty directory is only reused when its ``config.json``
    is of this kind and holds exactly this config (``what`` names the kind of config in the
    refusal). A ``config.json`` without a kind is not a run this sand-jax wrote. Anything else
    is refused, never overwritten; a directory that cannot be created is a :class:`ConfigError` too.
    """
    if kind not in KIND_PROGRAMS:
        raise ValueError(f"kind must be one of {tuple(KIND_PROGRAMS)}; got {kind!r}")
    config_path = workdir / CONFIG_FILE
    if workdir.exists() and not workdir.is_dir():
        raise ConfigError(f"workdir: {workdir} exists and is not a directory")
    if workdir.is_dir() and any(workdir.iterdir()):
        if not config_path.is_file():
            raise ConfigError(
                f"workdir: {workdir} is not empty and holds no {CONFIG_FILE}; refusing to write into it"
            )
        try:
            data = json.loads(config_path.read_text())
        except ValueError as e:
            raise ConfigError(f"workdir: {config_path} is not {what} ({e})") from None
        # The kind first: another trainer's run is named as such, not as a config that fails to parse.
        saved_kind = data.get("kind") if isinstance(data, dict) else None
        if saved_kind is None:
            raise ConfigError(f"workdir: {config_path} names no run kind (not a run this sand-jax "
                              "wrote); refusing to write into it — use another --workdir")
        if saved_kind != kind:
            program = KIND_PROGRAMS.get(saved_kind, repr(saved_kind))
            raise ConfigError(f"workdir: {workdir} holds a {program} run, not a {KIND_PROGRAMS[kind]} run; "
                              f"refusing to write into it — use another --workdir")
        try:
            saved = dataclass_from_json(type(config), data)
        except (ValueError, TypeError) as e:
            raise ConfigError(f"workdir: {config_path} is not {what} ({e})") from None
        saved = _stored_paths_read_here(saved)
        if saved != config:
            differ = [f.name for f in dataclasses.fields(config) if getattr(saved, f.name) != getattr(config, f.name)]
            raise ConfigError(
                f"workdir: {workdir} holds a run with a different config (differs in: "
                f"{', '.join(differ)}); refusing to overwrite it — use another --workdir"
            )
        return True
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"kind": kind, **dataclass_to_json(config)}, indent=2, sort_keys=True)
        write_text_atomic(config_path, text)  # atomic: a reader never sees half a config
    except OSError as e:
        raise ConfigError(f"workdir: cannot create {workdir} ({e.strerror or e})") from None
    return False


def check_workdir(workdir: Path) -> None:
    """Refuses a workdir that cannot be created or written (under a file, or in a read-only
    folder), before anything of the run is built or written."""
    check_folder(workdir, ConfigError, file="workdir: {path} exists and is not a directory",
                 under_file="workdir: cannot create {path}: {where} is a file, not a folder",
                 read_only="workdir: cannot create or write {path}: {where} is not writable")


CORRUPT_SUBDIR = "corrupt_checkpoints"


def restore_latest_intact(workdir: Path, abstract_state: Any, log: Callable[[str], None]) -> tuple[int, Any]:
    """``(step, state)`` of the newest checkpoint of ``workdir`` that restores and verifies
    (``(0, None)`` when the run saved none). Newer damaged steps are moved, never deleted, to
    ``workdir/corrupt_checkpoints/`` (so that the resumed run can save those steps again), each
    with a warning naming it; when no step is intact nothing is moved and the run is refused."""
    step, state, _ = restore_run(workdir, abstract_state, log)
    return step, state


def restore_run(
    workdir: Path, abstract_state: Any, log: Callable[[str], None], *, move_damaged: bool = True
) -> tuple[int, Any, dict[str, Any] | None]:
    """:func:`restore_latest_intact`, also returning this process's data iterator state of the
    restored step (None for a step saved without one). A step whose iterator state cannot be
    read is damaged like one whose arrays cannot. ``move_damaged=False`` (processes other than
    0) only reads, and warns."""
    mngr = ckpt.manager(workdir, read_only=True)
    try:
        steps = sorted(mngr.all_steps(), reverse=True)
        bad: list[tuple[int, str]] = []
        data_state = None
        for step in steps:
            try:
                state = ckpt.read_step(mngr, step, abstract_state)
                data_state = ckpt.read_data_state(mngr, step)
                break
            except ckpt.CheckpointError as e:
                bad.append((step, str(e)))
        else:
            state = None
    finally:
        mngr.close()
    if not steps:
        return 0, None, None
    if state is None:
        raise ckpt.CheckpointError(
            f"workdir: no intact checkpoint in {workdir} (newest: {bad[0][1]}); nothing was changed "
            f"— move the damaged steps out of {workdir / ckpt.CHECKPOINT_SUBDIR} to start afresh"
        )
    for step, why in bad:
        if not move_damaged:
            log(f"warning: checkpoint step {step} is damaged ({why}); process 0 moves it")
            continue
        target = workdir / CORRUPT_SUBDIR / str(step)
        n = 1
        while target.exists():
            n += 1
            target = workdir / CORRUPT_SUBDIR / f"{step}.{n}"
        target.parent.mkdir(exist_ok=True)
        os.replace(workdir / ckpt.CHECKPOINT_SUBDIR / str(step), target)
        log(f"warning: checkpoint step {step} is damaged ({why}); moved it to {target}")
    return int(steps[len(bad)]), state, data_state


def trim_metrics(path: Path, step: int) -> None:
    """Keeps the lines of ``metrics.jsonl`` up to the restored ``step`` (none when no checkpoint
    was restored): the resumed run writes the later ones again, identically, so a run killed
    between logging and saving leaves no duplicate. A line cut short by a kill is dropped."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            logged = json.loads(line)["step"]
        except (ValueError, KeyError, TypeError):
            continue
        if step > 0 and isinstance(logged, int) and logged <= step:
            kept.append(line)
    write_text_atomic(path, "".join(k + "\n" for k in kept))


def _stored_paths_read_here(saved: Any) -> Any:
    """A config.json written before the path fields were stored absolute holds them as typed:
    they are read relative to this folder, as the command being rerun reads its own, so that
    the same command still resumes its run (where it was started is not recorded: such a run
    compares as it did before). A run written now holds absolute paths, which this leaves
    unchanged: the same relative flags from another folder differ, and the run is refused."""
    updates: dict[str, Any] = {}
    for name in ("init_from", "features"):
        value = getattr(saved, name, None)
        if isinstance(value, str) and value not in ("", "none"):
            updates[name] = absolute_spec(value)
    for name in ("data_root", "kitti_root"):
        value = getattr(saved, name, None)
        if isinstance(value, str) and value:
            updates[name] = os.path.abspath(value)
    return dataclasses.replace(saved, **updates) if updates else saved


def fmt_time(seconds: float) -> str:
    """``M:SS`` under an hour, ``HhMM`` from an hour on (``--:--`` for an unknown, non-finite
    time): the ETA of every trainer's progress line."""
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(seconds)
    return f"{seconds // 60:d}:{seconds % 60:02d}" if seconds < 3600 else f"{seconds // 3600}h{seconds // 60 % 60:02d}"


def exit_status(run: Callable[[], Any]) -> int:
    """Runs a command's body and maps its known errors to one line on stderr and an exit code:
    3 for a run stopped on a non-finite loss or state (:class:`TrainingError`,
    :class:`sand_jax.checkpoint.NonFiniteStateError`), 2 for bad settings, data, checkpoints or
    paths (:func:`sand_jax.cli.run_main`)."""
    # sand_jax.cli.run_main: ConfigError, DataError and CheckpointError are ValueErrors, and any
    # other ValueError or OSError from bad input is one line too (exit 2), not a traceback.
    def body() -> int:
        run()  # its value is not an exit status
        return 0

    return run_main("", body, codes={TrainingError: 3, NonFiniteStateError: 3})
