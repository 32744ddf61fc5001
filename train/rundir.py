"""What the three trainers (``train.main``, ``train.disparity``, ``train.posenet``) share about
their run directory and their command line: the config file that makes a rerun a resume, and
the exit codes (0 done, 2 bad settings, data or checkpoints, 3 a non-finite loss)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from train.config import ConfigError, dataclass_from_json, dataclass_to_json

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"


class TrainingError(RuntimeError):
    """The run cannot go on (for instance a non-finite loss); the message names the step."""


def prepare_workdir(config: Any, workdir: Path, *, what: str = "a sand-jax training config") -> bool:
    """Creates or checks the run directory of the config dataclass ``config``; returns True when
    it resumes an existing run.

    A non-empty directory is only reused when its ``config.json`` holds exactly this config
    (``what`` names the kind of config in the refusal); anything else is refused, never
    overwritten.
    """
    config_path = workdir / CONFIG_FILE
    if workdir.exists() and not workdir.is_dir():
        raise ConfigError(f"workdir: {workdir} exists and is not a directory")
    if workdir.is_dir() and any(workdir.iterdir()):
        if not config_path.is_file():
            raise ConfigError(
                f"workdir: {workdir} is not empty and holds no {CONFIG_FILE}; refusing to write into it"
            )
        try:
            saved = dataclass_from_json(type(config), json.loads(config_path.read_text()))
        except (ValueError, TypeError) as e:
            raise ConfigError(f"workdir: {config_path} is not {what} ({e})") from None
        if saved != config:
            differ = [f.name for f in dataclasses.fields(config) if getattr(saved, f.name) != getattr(config, f.name)]
            raise ConfigError(
                f"workdir: {workdir} holds a run with a different config (differs in: "
                f"{', '.join(differ)}); refusing to overwrite it — use another --workdir"
            )
        return True
    workdir.mkdir(parents=True, exist_ok=True)
    tmp = config_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(dataclass_to_json(config), indent=2, sort_keys=True))
    os.replace(tmp, config_path)  # atomic: a reader never sees half a config
    return False


def exit_status(run: Callable[[], Any]) -> int:
    """Runs a command's body and maps its known errors to one line on stderr and an exit code."""
    from sand_jax.checkpoint import CheckpointError
    from sand_jax.data.record import DataError

    try:
        run()
    except TrainingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (ConfigError, DataError, CheckpointError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0
