"""What every trainer's config shares, below the configs themselves: :class:`ConfigError`, the
field parser of the flags (:func:`field_parser`), the JSON round trip
(:func:`dataclass_to_json`, :func:`dataclass_from_json`) and the seed bound; and for the
fine-tuning trainers (``train.disparity``, ``train.posenet``) fields in sections, the flags
generated from the fields, and the checks of the loop's own knobs (:mod:`train.finetune`).

``train.main``'s config (:mod:`train.config`) and each fine-tuning trainer's config module are
built on this one; it imports none of them.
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

__all__ = ["SECTIONS", "SEED_LIMIT", "ConfigError", "SectionedConfig", "absolute_paths", "build_parser",
           "check_model_fields", "checker", "command_line", "dataclass_from_json", "dataclass_to_json", "dumps",
           "field", "field_parser", "validate_loop"]

SECTIONS = ("model", "optim", "data", "run")

C = TypeVar("C")
Need = Callable[[bool, str, str], None]


class ConfigError(ValueError):
    """An impossible or unknown setting; the message names it."""


def _jsonable(v):
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # 'inf', '-inf', 'nan': JSON has no such numbers
    return v


SEED_LIMIT = 2**32  # jax.random.key(seed) wraps seeds at 2**32: larger ones would repeat runs


def field_parser(tp) -> Any:
    """The argparse ``type=`` of a config field of type ``tp``: tuples as comma-separated
    lists, bools as true/false (also 1/0, yes/no, on/off). Shared by every trainer's flags."""
    return _field_parser(tp)


def _field_parser(tp) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        conv = _field_parser(typing.get_args(tp)[0])  # tuple[int, int] and tuple[str, ...]
        return lambda s: tuple(conv(x) for x in s.split(",") if x != "")
    if tp is bool:
        def parse_bool(s: str) -> bool:
            if s.lower() in ("1", "true", "yes", "on"):
                return True
            if s.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")
        return parse_bool
    return tp


def _from_jsonable(tp: Any, v: Any, name: str) -> Any:
    """One JSON value as a field of type ``tp`` (the inverse of :func:`_jsonable`); a value of
    another type is a ``TypeError`` naming the field."""
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(v, list) or (args[-1] is not Ellipsis and len(v) != len(args)):
            raise TypeError(f"{name}: expected a list for {tp}, got {v!r}")
        return tuple(_from_jsonable(args[0], x, name) for x in v)
    if tp is float:
        if isinstance(v, str) and v in ("inf", "-inf", "nan"):
            return float(v)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    elif tp is int and isinstance(v, int) and not isinstance(v, bool):
        return v
    elif tp is bool and isinstance(v, bool):
        return v
    elif tp is str and isinstance(v, str):
        return v
    raise TypeError(f"{name}: expected {tp.__name__}, got {v!r}")


def dataclass_to_json(config: Any) -> dict[str, Any]:
    """A config dataclass as JSON values (tuples as lists, non-finite floats as strings)."""
    return {f.name: _jsonable(getattr(config, f.name)) for f in dataclasses.fields(config)}


def dataclass_from_json(cls: type, data: dict[str, Any]) -> Any:
    """The inverse of :func:`dataclass_to_json` for the config dataclass ``cls`` (extra keys,
    e.g. checkpoint markers, are ignored; a value of the wrong type is a ``TypeError`` naming
    the field)."""
    if not isinstance(data, dict):
        raise TypeError(f"expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    values = {
        f.name: _from_jsonable(hints[f.name], data[f.name], f.name)
        for f in dataclasses.fields(cls) if f.name in data
    }
    return cls(**values)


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
