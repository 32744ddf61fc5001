"""The configuration of ``python -m train.disparity``: one typed, frozen dataclass in sections,
every field a flag (``--field-name VALUE``, tuples comma-separated), validated as a whole before
anything is written (:class:`ConfigError` names the first impossible setting; exit status 2).
"""

from __future__ import annotations

import dataclasses
import math

from train import config_base
from train.config_base import SECTIONS, ConfigError, SectionedConfig, checker, validate_loop  # noqa: F401 (re-exported)
from train.config_base import field as _field

TASKS = ("disparity", "segmentation")
DATA_SOURCES = ("rendered", "disparity")


@dataclasses.dataclass(frozen=True)
class DisparityConfig(SectionedConfig):
    """Every knob of a cost-volume head run (defaults: the ~20-CPU-minute disparity run).

    Sections: ``model`` (the SAND branch it starts from and the head), ``optim`` (the update
    steps), ``data`` (the training pairs), ``run`` (seed and bookkeeping).
    """

    task: str = _field("model", "disparity")  # disparity | segmentation
    # The SAND branch: a MODEL (sand_jax.models: a run directory or step folder, a .pt/.pth
    # file, random:N[:SEED], init:RUN, pretrained:NAME), or "" for random:n_dims (random:N
    # without a SEED is seeded by --seed, train.finetune.load_branch).
    features: str = _field("model", "")
    n_dims: int = _field("model", 32)  # only for features = "" (random)
    max_disparity: int = _field("model", 32)  # D at training resolution; a multiple of 16
    width: int = _field("model", 16)  # hourglass width (PSMNet: 32)
    pooling: str = _field("model", "average")  # average | strided: features -> 1/4 for the volume
    skip: bool = _field("model", True)  # the early-feature skip (sand_jax.heads.hourglass)
    # Disparity only: add the full-resolution WTA distance of the features (learned sharpness)
    # to the hourglass's scores (sand_jax.heads.distance_prior; not in the paper): docs/disparity-segmentation.md.
    distance_prior: bool = _field("model", False)
    # Disparity only: where the 1/4-scale volume's levels land on the full-resolution disparity
    # axis (sand_jax.heads.upsample_volume): align_corners (PSMNet's F.upsample) or exact.
    disparity_levels: str = _field("model", "align_corners")
    # The 3-D convolutions: matmul (sums of GEMMs: ~4x faster steps on XLA:CPU, slower to
    # compile) or lax (XLA's own convolutions).
    conv_impl: str = _field("model", "matmul")

    steps: int = _field("optim", 900)
    learning_rate: float = _field("optim", 1e-3)  # PSMNet: Adam 1e-3
    # The SAND branch is frozen for the first finetune_after steps, then trained at
    # learning_rate * feature_lr_scale (its BN keeps its running statistics: batches are small).
    finetune_after: int = _field("optim", 700)
    feature_lr_scale: float = _field("optim", 0.1)
    batch_size: int = _field("optim", 1)
    grad_clip: float = _field("optim", 0.0)  # global-norm clipping; 0 disables (PSMNet: none)

    data: str = _field("data", "rendered")  # rendered | disparity (KITTI stereo layout)
    data_root: str = _field("data", "")  # --data disparity: e.g. data_scene_flow/training
    left_dir: str = _field("data", "image_2")
    right_dir: str = _field("data", "image_3")
    disparity_dir: str = _field("data", "disp_occ_0")  # PSMNet trains on disp_occ (all valid GT)
    crop_hw: tuple[int, int] = _field("data", (64, 128))
    augment: float = _field("data", 0.5)  # rendered: per-view photometric strength
    # rendered: the disparity range the scenes' baselines are drawn for (0: max_disparity). A
    # range below D leaves the head levels above every training disparity, as PSMNet's D = 192
    # lies above most KITTI disparities: soft argmin then never trains against the volume's top.
    data_disparity: int = _field("data", 0)

    seed: int = _field("run", 0)
    log_every: int = _field("run", 25)
    checkpoint_every: int = _field("run", 100)
    keep_checkpoints: int = _field("run", 2)
    eval_pairs: int = _field("run", 8)  # held-out rendered pairs of the closing evaluation (0: skip)


def validate(c: DisparityConfig) -> None:
    """Raises :class:`ConfigError` naming the first impossible setting (paths are checked when
    the source and the features are built, still before anything is written)."""

    need = checker(c)
    validate_loop(c, need)
    need(c.task in TASKS, "task", f"must be one of {', '.join(TASKS)}")
    need(c.data in DATA_SOURCES, "data", f"must be one of {', '.join(DATA_SOURCES)}")
    need(c.data != "disparity" or bool(c.data_root), "data_root", "--data disparity needs --data-root DIR")
    need(c.task == "disparity" or not c.distance_prior, "distance_prior", "is for --task disparity only")
    need(c.task != "segmentation" or c.data == "rendered", "data",
         "--task segmentation needs class labels: --data rendered")
    need(c.disparity_levels in ("align_corners", "exact"), "disparity_levels", "must be align_corners or exact")
    need(c.n_dims >= 1, "n_dims", "must be at least 1")
    need(len(c.crop_hw) == 2 and all(n >= 16 and n % 16 == 0 for n in c.crop_hw), "crop_hw",
         "must be H,W, multiples of 16 (the 1/4-scale volume halves twice)")
    need(c.max_disparity >= 16 and c.max_disparity % 16 == 0, "max_disparity", "must be a positive multiple of 16")
    need(c.max_disparity < c.crop_hw[1], "max_disparity", f"must be below the crop width {c.crop_hw[1]}")
    need(0 <= c.data_disparity <= c.max_disparity, "data_disparity", f"must be 0 (= max_disparity) or in [1, max_disparity = {c.max_disparity}]")
    need(c.data == "rendered" or not c.data_disparity, "data_disparity", "is for --data rendered only")
    need(c.width >= 1, "width", "must be at least 1")
    need(c.pooling in ("average", "strided"), "pooling", "must be average or strided")
    need(c.conv_impl in ("matmul", "lax"), "conv_impl", "must be matmul or lax")
    need(0 <= c.finetune_after <= c.steps, "finetune_after", f"must be in [0, steps = {c.steps}] (steps: never)")
    need(c.grad_clip >= 0, "grad_clip", "must be non-negative (0 disables)")
    need(0 <= c.augment < math.inf, "augment", "must be finite and non-negative")
    need(c.eval_pairs >= 0, "eval_pairs", "must be non-negative")


# build_parser(), parse_args(argv) -> (config, workdir), from_json(data) -> config
build_parser, parse_args, from_json = config_base.command_line(
    DisparityConfig, validate, prog="python -m train.disparity", workdir_default="runs/disparity-<task>-<time>",
    description="Train a cost-volume head (disparity or segmentation) on SAND features.")
dumps = config_base.dumps
