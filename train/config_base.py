"""What the configs of the fine-tuning trainers (``train.disparity``, ``train.posenet``) share:
fields in sections, the flags generated from the fields, the JSON round trip, and the checks of
the loop's own knobs (:mod:`train.finetune`). Each trainer's config module declares its frozen
dataclass on :class:`SectionedConfig` and adds its own checks.

The helpers of ``train.main``'s config (:func:`train.config.field_parser`,
:func:`train.config.dataclass_to_json`, :func:`train.config.dataclass_from_json`) are used, not
repeated.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import typing
from collections.abc import Callable
from typing import Any, TypeVar

from sand_jax.models import ModelSpecError, absolute_spec, check_spec
from train.config import SEED_LIMIT, ConfigError, dataclass_from_json, dataclass_to_json, field_parser

__all__ = ["SECTIONS", "ConfigError", "SectionedConfig", "absolute_paths", "build_parser", "check_model_fields",
           "checker", "command_line", "dumps", "field", "validate_loop"]

SECTIONS = ("model", "optim", "data", "run")

C = TypeVar("C")
Need = Callable[[bool, str, str], None]


def field(section: str, default: Any) -> Any:
    """A dataclass field of ``section`` (one of :data:`SECTIONS`)."""
    if section not in SECTIONS:
        raise ValueError(f"unknown config section {section!r}; choose from {SECTIONS}")
    return dataclasses.field(default=default, metadata={"section": section})


class SectionedConfig:
    """Methods of a config dataclass whose fields are :func:`field` s."""

    def section(self, name: str) -> dict[str, Any]:
        """The fields of section ``name`` and their values."""
        if name not in SECTIONS:
            raise ValueError(f"unknown config section {name!r}; choose from {SECTIONS}")
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["section"] == name}

    def to_json(self) -> dict[str, Any]:
        return dataclass_to_json(self)


def checker(config: Any) -> Need:
    """``need(ok, field, why)``: raises :class:`ConfigError` ``'<flag>: <why> (got <value>)'``
    unless ``ok``."""

    def need(ok: bool, name: str, why: str) -> None:
        if not ok:
            raise ConfigError(f"{name.replace('_', '-')}: {why} (got {getattr(config, name)!r})")

    return need


def validate_loop(c: Any, need: Need) -> None:
    """The checks of the fields every fine-tuning config has (the loop's length, learning
    rates, batch, seed and bookkeeping)."""
    need(c.steps >= 1, "steps", "must be at least 1")
    need(0 < c.learning_rate < math.inf, "learning_rate", "must be finite and positive")
    need(0 <= c.feature_lr_scale < math.inf, "feature_lr_scale", "must be finite and non-negative")
    need(c.batch_size >= 1, "batch_size", "must be at least 1")
    need(0 <= c.seed < SEED_LIMIT, "seed", "must be in [0, 2**32)")
    need(c.log_every >= 1, "log_every", "must be at least 1")
    need(c.checkpoint_every >= 1, "checkpoint_every", "must be at least 1")
    need(c.keep_checkpoints >= 1, "keep_checkpoints", "must be at least 1")


def build_parser(cls: type, *, prog: str, description: str, workdir_default: str) -> argparse.ArgumentParser:
    """``--workdir`` and one flag per field of the config dataclass ``cls`` (tuples
    comma-separated, booleans true/false or bare: ``--finetune`` alone means true)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--workdir", default=None, help=f"run directory (default: {workdir_default}); "
                        "an existing run of this trainer with the same config is resumed")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
        bare = {"nargs": "?", "const": True} if hints[f.name] is bool else {}
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=field_parser(hints[f.name]),
                            default=None, metavar=f.name.upper(), help=f"(default: {shown!r})", **bare)
    return parser


def command_line(cls: type[C], validate: Callable[[C], None], *, prog: str, description: str,
                 workdir_default: str) -> tuple[Callable[[], argparse.ArgumentParser],
                                                Callable[[list[str] | None], tuple[C, str | None]],
                                                Callable[[dict[str, Any]], C]]:
    """``(build_parser, parse_args, from_json)`` of a trainer's config dataclass ``cls``:
    ``parse_args(argv)`` turns flags into a validated config and the workdir (None: default;
    bad flags exit 2, an impossible config is a :class:`ConfigError`); ``from_json(data)`` reads
    the config saved by its ``to_json`` (other keys ignored, types checked)."""

    def build() -> argparse.ArgumentParser:
        return build_parser(cls, prog=prog, description=description, workdir_default=workdir_default)

    def parse_args(argv: list[str] | None) -> tuple[C, str | None]:
        ns = build().parse_args(argv)
        config = cls(**{k: v for k, v in vars(ns).items() if k != "workdir" and v is not None})
        config = absolute_paths(config)
        check_model_fields(config)
        validate(config)
        return config, ns.workdir

    def from_json(data: dict[str, Any]) -> C:
        return dataclass_from_json(cls, data)

    parse_args.__doc__ = f"Flags of ``{prog}`` -> a validated {cls.__name__} and the workdir (None: default)."
    from_json.__doc__ = f"The {cls.__name__} saved by its ``to_json`` (other keys are ignored; types checked)."
    return build, parse_args, from_json


def absolute_paths(config: C) -> C:
    """``config`` with its path fields absolute: ``features`` (a MODEL: the path it names;
    ``''``, ``none`` and ``random:``/``pretrained:`` specs unchanged) and ``data_root``, so that
    a run names the same network and data from any folder."""
    names = {f.name for f in dataclasses.fields(config)}
    updates: dict[str, Any] = {}
    if "features" in names and config.features not in ("", "none"):
        updates["features"] = absolute_spec(config.features)
    if "data_root" in names and config.data_root:
        updates["data_root"] = os.path.abspath(config.data_root)
    return dataclasses.replace(config, **updates)


def check_model_fields(config: Any) -> None:
    """Refuses a ``features`` MODEL whose string alone is wrong (``random:32:-1``, a seed
    beyond 2**32: :func:`sand_jax.models.check_spec`) as a :class:`ConfigError` naming the
    flag, before the data or the network is loaded; ``''`` and ``none`` are the trainer's
    own to judge."""
    features = getattr(config, "features", None)
    if isinstance(features, str) and features.strip() and features != "none":
        try:
            check_spec(features)
        except ModelSpecError as e:
            raise ConfigError(f"features: {e}") from None


def dumps(config: Any) -> str:
    return json.dumps(config.to_json(), indent=2, sort_keys=True)
