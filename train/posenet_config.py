"""The configuration of ``python -m train.posenet``: one typed, frozen dataclass in sections,
every field a flag (``--field-name VALUE``, tuples comma-separated, booleans true/false or a
bare ``--finetune``), validated as a whole before anything is written (:class:`ConfigError`
names the first impossible setting; exit status 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import typing
from typing import Any

from train.config import ConfigError, dataclass_from_json, dataclass_to_json, field_parser

SECTIONS = ("model", "optim", "data", "run")


def _field(section: str, default: Any) -> Any:
    return dataclasses.field(default=default, metadata={"section": section})


@dataclasses.dataclass(frozen=True)
class PoseNetConfig:
    """Every knob of a PoseNet run (defaults: a few CPU minutes on the rendered scene).

    Sections: ``model`` (the input features and the regressor), ``optim`` (the update steps),
    ``data`` (the scene), ``run`` (seed and bookkeeping).
    """

    # The input: a train.main run directory (or one of its checkpoints), a published PyTorch
    # checkpoint (.pt/.pth), random:N (a random N-channel SAND network, seeded by --seed), or
    # none (the raw-image regressor, PoseNet's baseline).
    features: str = _field("model", "random:32")
    finetune: bool = _field("model", False)  # train the SAND branch too (at feature_lr_scale)
    blocks: tuple[int, ...] = _field("model", (1, 1, 1, 1))  # BasicBlocks per stage; ResNet34: 3,4,6,3
    width: int = _field("model", 16)  # channels of the first stage (ResNet34: 64)

    steps: int = _field("optim", 600)
    # Constant, as in the paper (PoseNet's own SGD schedule aside); Adam, as the other heads.
    learning_rate: float = _field("optim", 1e-3)
    batch_size: int = _field("optim", 16)
    beta: float = _field("optim", 10.0)  # orientation weight; PoseNet: 120-750 on city-scale scenes
    # With --finetune, the SAND branch is frozen for the first finetune_after steps, then
    # trained at learning_rate * feature_lr_scale (its batch norm keeps its running statistics).
    # 0.01, not 0.1: Adam's first steps move every weight by about its learning rate, and one
    # step at 1e-4 already tripled the eval-mode loss of the default run's regressor (README).
    finetune_after: int = _field("optim", 0)
    feature_lr_scale: float = _field("optim", 0.01)
    # After the last step, replace the regressor's batch-norm running averages by the statistics
    # of the whole training split under the final input features (precise BN). With --finetune
    # the features move every step and the running averages lag them (README, PoseNet).
    recompute_bn: bool = _field("optim", True)

    # A Cambridge Landmarks scene folder (dataset_train.txt, dataset_test.txt), or "" for the
    # rendered scene of scene_seed (rendered once into runs/posenet-scenes/).
    data_root: str = _field("data", "")
    image_hw: tuple[int, int] = _field("data", (64, 96))  # every image is resized to this
    scene_seed: int = _field("data", 0)
    n_train: int = _field("data", 200)  # rendered scene only
    n_test: int = _field("data", 60)  # rendered scene only

    seed: int = _field("run", 0)
    log_every: int = _field("run", 25)
    checkpoint_every: int = _field("run", 100)
    keep_checkpoints: int = _field("run", 2)

    def section(self, name: str) -> dict[str, Any]:
        if name not in SECTIONS:
            raise ValueError(f"unknown config section {name!r}; choose from {SECTIONS}")
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["section"] == name}

    def to_json(self) -> dict[str, Any]:
        return dataclass_to_json(self)

    @property
    def raw(self) -> bool:
        """The raw-image regressor (no SAND branch)."""
        return self.features == "none"


def random_dims(spec: str) -> int | None:
    """N of ``random:N``; None for any other spec."""
    m = re.fullmatch(r"random:(\d+)", spec)
    return int(m.group(1)) if m else None


def validate(c: PoseNetConfig) -> None:
    """Raises :class:`ConfigError` naming the first impossible setting (paths are checked when
    the features and the data are loaded, still before anything is written)."""

    def need(ok: bool, field: str, why: str) -> None:
        if not ok:
            raise ConfigError(f"{field.replace('_', '-')}: {why} (got {getattr(c, field)!r})")

    need(bool(c.features.strip()), "features", "must be a run, a .pt/.pth file, random:N or none")
    need(not c.features.startswith("random:") or (random_dims(c.features) or 0) >= 1, "features",
         "random features are random:N with N >= 1")
    need(not (c.finetune and c.raw), "finetune", "--features none has no SAND branch to fine-tune")
    need(1 <= len(c.blocks) <= 5 and all(b >= 1 for b in c.blocks), "blocks",
         "must be 1 to 5 positive counts per stage (ResNet34: 3,4,6,3)")
    need(c.width >= 1, "width", "must be at least 1")
    need(c.steps >= 1, "steps", "must be at least 1")
    need(0 < c.learning_rate < math.inf, "learning_rate", "must be finite and positive")
    need(c.batch_size >= 1, "batch_size", "must be at least 1")
    need(0 <= c.beta < math.inf, "beta", "must be finite and non-negative")
    need(0 <= c.finetune_after < c.steps or not c.finetune, "finetune_after",
         f"must be in [0, steps = {c.steps}) with --finetune")
    need(0 <= c.feature_lr_scale < math.inf, "feature_lr_scale", "must be finite and non-negative")
    need(len(c.image_hw) == 2 and all(16 <= n <= 1024 for n in c.image_hw), "image_hw", "must be H,W in [16, 1024]")
    need(c.n_train >= c.batch_size, "n_train", f"must be at least batch-size = {c.batch_size}")
    need(c.n_test >= 1, "n_test", "must be at least 1")
    need(0 <= c.scene_seed < 2**32, "scene_seed", "must be in [0, 2**32)")
    need(0 <= c.seed < 2**32, "seed", "must be in [0, 2**32)")
    need(c.log_every >= 1, "log_every", "must be at least 1")
    need(c.checkpoint_every >= 1, "checkpoint_every", "must be at least 1")
    need(c.keep_checkpoints >= 1, "keep_checkpoints", "must be at least 1")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m train.posenet",
        description="Train a PoseNet regressor of camera pose on SAND features (or raw images).",
    )
    parser.add_argument("--workdir", default=None, help="run directory (default: runs/posenet-<features>-<time>); "
                        "an existing run with the same config is resumed")
    hints = typing.get_type_hints(PoseNetConfig)
    for f in dataclasses.fields(PoseNetConfig):
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
        bare = {"nargs": "?", "const": True} if hints[f.name] is bool else {}  # --finetune alone means true
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=field_parser(hints[f.name]),
                            default=None, metavar=f.name.upper(), help=f"(default: {shown!r})", **bare)
    return parser


def parse_args(argv: list[str] | None) -> tuple[PoseNetConfig, str | None]:
    """Flags -> a validated config and the workdir (None: default). Bad flags exit 2 (argparse)."""
    ns = build_parser().parse_args(argv)
    values = {k: v for k, v in vars(ns).items() if k != "workdir" and v is not None}
    config = PoseNetConfig(**values)
    validate(config)
    return config, ns.workdir


def from_json(data: dict[str, Any]) -> PoseNetConfig:
    """The config saved by :meth:`PoseNetConfig.to_json` (other keys are ignored; types checked)."""
    return dataclass_from_json(PoseNetConfig, data)


def dumps(config: PoseNetConfig) -> str:
    return json.dumps(config.to_json(), indent=2, sort_keys=True)
