"""The configuration of ``python -m train.posenet``: one typed, frozen dataclass in sections,
every field a flag (``--field-name VALUE``, tuples comma-separated, booleans true/false or a
bare ``--finetune``), validated as a whole before anything is written (:class:`ConfigError`
names the first impossible setting; exit status 2).
"""

from __future__ import annotations

import dataclasses
import math

from train import config_base
from train.config_base import SECTIONS, ConfigError, SectionedConfig, checker, validate_loop  # noqa: F401 (re-exported)
from train.config_base import field as _field


@dataclasses.dataclass(frozen=True)
class PoseNetConfig(SectionedConfig):
    """Every knob of a PoseNet run (defaults: a few CPU minutes on the rendered scene).

    Sections: ``model`` (the input features and the regressor), ``optim`` (the update steps),
    ``data`` (the scene), ``run`` (seed and bookkeeping).
    """

    # The input: a MODEL (sand_jax.models: a run directory or step folder, a .pt/.pth file,
    # random:N[:SEED] (random:N alone is seeded by --seed), init:RUN, pretrained:NAME), or none
    # (the raw-image regressor, PoseNet's baseline).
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
    # step at 1e-4 already tripled the eval-mode loss of the default run's regressor (docs/posenet.md).
    finetune_after: int = _field("optim", 0)
    feature_lr_scale: float = _field("optim", 0.01)
    # After the last step, replace the regressor's batch-norm running averages by the statistics
    # of the whole training split under the final input features (precise BN). With --finetune
    # the features move every step and the running averages lag them (docs/posenet.md).
    recompute_bn: bool = _field("optim", True)

    # A Cambridge Landmarks scene folder (dataset_train.txt, dataset_test.txt), or "" for the
    # rendered scene of scene_seed (rendered once into runs/posenet-scenes/).
    data_root: str = _field("data", "")
    image_hw: tuple[int, int] = _field("data", (64, 96))  # every image is resized to this
    scene_seed: int = _field("data", 0)
    n_train: int = _field("data", 200)  # rendered scene only (ignored with --data-root)
    n_test: int = _field("data", 60)  # rendered scene only (ignored with --data-root)

    seed: int = _field("run", 0)
    log_every: int = _field("run", 25)
    checkpoint_every: int = _field("run", 100)
    keep_checkpoints: int = _field("run", 2)

    @property
    def raw(self) -> bool:
        """The raw-image regressor (no SAND branch)."""
        return self.features == "none"


def validate(c: PoseNetConfig) -> None:
    """Raises :class:`ConfigError` naming the first impossible setting (paths are checked when
    the features and the data are loaded, still before anything is written)."""

    need = checker(c)
    validate_loop(c, need)
    need(bool(c.features.strip()), "features", "must be a MODEL (run, .pt/.pth file, random:N, init:RUN, ...) or none")
    need(not (c.finetune and c.raw), "finetune", "--features none has no SAND branch to fine-tune")
    need(1 <= len(c.blocks) <= 5 and all(b >= 1 for b in c.blocks), "blocks",
         "must be 1 to 5 positive counts per stage (ResNet34: 3,4,6,3)")
    need(c.width >= 1, "width", "must be at least 1")
    need(0 <= c.beta < math.inf, "beta", "must be finite and non-negative")
    need(0 <= c.finetune_after < c.steps or not c.finetune, "finetune_after",
         f"must be in [0, steps = {c.steps}) with --finetune")
    need(len(c.image_hw) == 2 and all(16 <= n <= 1024 for n in c.image_hw), "image_hw", "must be H,W in [16, 1024]")
    if not c.data_root:  # the rendered scene's sizes; a real scene's split is checked when read
        need(c.n_train >= c.batch_size, "n_train", f"must be at least batch-size = {c.batch_size} (rendered scene)")
        need(c.n_test >= 1, "n_test", "must be at least 1")
    need(0 <= c.scene_seed < 2**32, "scene_seed", "must be in [0, 2**32)")


# build_parser(), parse_args(argv) -> (config, workdir), from_json(data) -> config
build_parser, parse_args, from_json = config_base.command_line(
    PoseNetConfig, validate, prog="python -m train.posenet", workdir_default="runs/posenet-<features>-<time>",
    description="Train a PoseNet regressor of camera pose on SAND features (or raw images).")
dumps = config_base.dumps
