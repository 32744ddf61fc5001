"""The training configuration: one typed dataclass, the paper's presets, command-line overrides.

Every field can be set from the command line as ``--field-name VALUE`` (tuples as
comma-separated lists, e.g. ``--crop-hw 192,256 --strategies G,L --margins 0.5,0.3``).
``--preset`` fills ``n_dims``, ``strategies`` and ``margins`` from the paper's variant; explicit
flags override it. The config is validated as a whole before anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import typing
from pathlib import Path
from typing import Any

from sand_jax import strategies as strategies_lib
from sand_jax.data import photos as photos_lib
from sand_jax.models import ModelSpecError, absolute_spec, check_spec
from sand_jax.nn.conv import CONV_IMPLS
from sand_jax.nn.network import DEFAULT_PADDING
from train.config_base import SEED_LIMIT, ConfigError, dataclass_from_json, dataclass_to_json, field_parser

DEFAULT_PRESET = "32D-GL"  # the best of G, L and GL on rendered scenes (docs/evaluation.md, Results)


# "stereo": the rendered scenes seen by their rectified stereo camera only (every pair a
# horizontal match), the data a stereo cost is trained on.
DATA_SOURCES = ("photos", "scenes", "stereo", "kitti", "disparity", "flow", "depth")
VALIDATION_DOMAINS = ("scenes", "stereo", "photos")  # --validation names


PRECISIONS = ("fp32", "bf16")  # compute dtype of the update step (--precision)


WHOLE_IMAGE_TEMPERATURE = 0.1  # the default temperature of every group's whole-image softmax

SECTIONS = ("model", "mining", "optim", "data", "run")
# What the compiled update step depends on (with the crop size, which picks compiler options).
STEP_SECTIONS = ("model", "mining", "optim")


# Bounds of the resource-sized options (memory grows with their product; stated in --help).
MAX_NEGATIVES = 1024  # --negatives and --hard-negatives, per positive and strategy
MAX_POSITIVES = 65536  # per pair
MAX_DISTRIBUTED_TIMEOUT = 86400


# The update step's memory, estimated from its sizes before anything is allocated (--crop-hw,
# --batch-size; docs/reliability.md): XLA:CPU's buffer assignment of the float32 step of the
# default 32D-GL, measured at 64 and 128 px crops, batches 1 and 2, 1024 and 4096 positives,
# 10 and 64 candidates and the whole-image objective at stride 1, grows by about 6.6 KiB per
# pixel of a pair (the image padded by the network's border), 0.2-0.4 KiB per mined candidate
# and 16.5 B per whole-image (positive, candidate) of a group; the figures below round each up.
STEP_FIXED_BYTES = 256 * 2**20  # weights, optimiser state, compiled program
STEP_BYTES_PER_PIXEL = 6 * 1024  # per padded pixel of a pair, plus the next per descriptor channel
STEP_BYTES_PER_PIXEL_CHANNEL = 32  # (7 KiB a pixel at 32 channels, against 6.6 measured)
STEP_BYTES_PER_CANDIDATE = 512  # per (positive, mined candidate, strategy)
STEP_BYTES_PER_WHOLE_IMAGE_PAIR = 24  # per (positive, whole-image candidate, group)
MIN_WHOLE_IMAGE_TEMPERATURE = 1e-3  # below: logits -d/t of 1e3 d and gradients that scale as 1/t
MAX_WHOLE_IMAGE_TEMPERATURE = 10.0  # above: a near-uniform softmax over distances of order 1 (inert)


def machine_memory_bytes() -> int:
    """This machine's physical memory (0 where the system does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return 0


def whole_image_candidates(crop_hw: tuple[int, int], stride: int) -> int:
    """The whole-image objective's candidate pixels of one image (every ``stride``-th row and
    column, from 0)."""
    return -(-int(crop_hw[0]) // int(stride)) * -(-int(crop_hw[1]) // int(stride))


def step_memory_bytes(c: "TrainConfig") -> int:
    """The estimated peak memory of one process's update step (see ``STEP_BYTES_*``): the
    pairs of its share of the batch, padded by the network's border, their mined candidates
    and, with the whole-image objective, its (positive, candidate) matrices."""
    h, w = (int(v) for v in c.crop_hw)
    pairs = -(-c.batch_size // c.num_processes) if c.num_processes > 0 else c.batch_size
    pixels = (h + 2 * DEFAULT_PADDING) * (w + 2 * DEFAULT_PADDING)
    groups = max(len(c.strategies), 1)
    per_pair = pixels * (STEP_BYTES_PER_PIXEL + STEP_BYTES_PER_PIXEL_CHANNEL * max(c.n_dims, 0))
    per_pair += STEP_BYTES_PER_CANDIDATE * c.positives * max(c.hard_negatives, c.negatives) * groups
    if c.whole_image_weight > 0:
        candidates = whole_image_candidates((h, w), max(c.whole_image_stride, 1))
        per_pair += STEP_BYTES_PER_WHOLE_IMAGE_PAIR * c.positives * candidates * groups
    return STEP_FIXED_BYTES + pairs * per_pair


def _memory_help() -> str:
    memory = machine_memory_bytes()
    return (f"with --batch-size, the step's estimated memory (about {STEP_BYTES_PER_PIXEL / 1024:.0f} KiB + "
            f"{STEP_BYTES_PER_PIXEL_CHANNEL} B per descriptor channel per pixel of each pair, the image "
            f"padded by {DEFAULT_PADDING} px) must fit in this machine's "
            + (f"{memory / 2**30:.0f} GiB" if memory else "memory"))


def max_data_workers() -> int:
    """The most --data-workers this machine takes: one per CPU (more only contend for cores
    with the training step and each other)."""
    return max(os.cpu_count() or 1, 1)


FIELD_HELP = {
    "negatives": f"at most {MAX_NEGATIVES}",
    "hard_negatives": f"0 or --negatives..{MAX_NEGATIVES}",
    "positives": f"at most {MAX_POSITIVES}",
    "data_workers": "at most the CPU count",
    "distributed_timeout": f"seconds, 1..{MAX_DISTRIBUTED_TIMEOUT}",
    "coordinator_address": "HOST:PORT, port 1..65535",
    "conv_impl": "custom (XLA's, every recorded recipe's arithmetic), onednn (faster on CPUs) or xla",
    "crop_hw": "H,W of at least 16 px; " + _memory_help(),
    "batch_size": "at least 1; with --crop-hw, " + _memory_help().removeprefix("with --batch-size, "),
    "whole_image_temperatures": f"each in [{MIN_WHOLE_IMAGE_TEMPERATURE:g}, {MAX_WHOLE_IMAGE_TEMPERATURE:g}]",
    "whole_image_min_radius": "px, below every group's outer radius and the crop's diagonal (else a group "
                              "has no candidate and its objective is inert)",
    "whole_image_stride": "px, 1..half the smaller --crop-hw side (at least 2 x 2 candidates)",
    "eval_points": f"0..{MAX_POSITIVES}",
}


def _field(section: str, default: Any) -> Any:
    return dataclasses.field(default=default, metadata={"section": section})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run (defaults: the embedded ~10-CPU-minute 32D-GL run on scenes).

    Each field belongs to one section (``SECTIONS``; ``TrainConfig.section(name)``): ``model``
    (the network and its loss groups), ``mining`` (negatives), ``optim`` (the update step's
    optimiser, schedule and batch), ``data`` (the training source) and ``run`` (seed, devices,
    bookkeeping). The update step depends on ``STEP_SECTIONS`` and the crop size only, so
    :func:`train.step.jitted_train_step` keys its compile cache on those.
    """

    # The model variant of the paper; n_dims/strategies/margins default to the preset's.
    preset: str = _field("model", DEFAULT_PRESET)
    n_dims: int = _field("model", 0)  # 0: the preset's
    # Names in sand_jax.strategies.STRATEGIES, or "alpha:beta".
    strategies: tuple[str, ...] = _field("model", ())
    margins: tuple[float, ...] = _field("model", ())
    # Unit-length descriptors per group (off: as the published network).
    l2_normalize: bool = _field("model", False)
    # Multiplies the randomly initialised final 1x1 kernel: the He-initialised network emits
    # descriptor distances far above the margins; a smaller scale starts the loss with both of
    # its terms active (scaling all descriptors leaves AUC unchanged). docs/evaluation.md, Results: levers.
    descriptor_init_scale: float = _field("model", 0.03)
    # Standardise each input image per channel before the network (beyond the paper:
    # sand_jax.nn.network.InputStandardization; a gain or offset of the image then changes
    # nothing). Added to a --init-from network that lacks it; one that has it keeps it.
    standardize_input: bool = _field("model", False)
    # Start from a trained network instead of a random one: any MODEL string (a run, a .pth,
    # pretrained:NAME; sand_jax.models) with this config's n_dims. "": random (the paper's).
    init_from: str = _field("model", "")

    # Data.
    # scenes | photos | kitti | disparity | flow | depth, or several comma-separated names
    # (a mixture, e.g. photos,scenes, weighted by data_weights). Rendered scenes by default:
    # parallax, occlusion and viewpoint change that photos under 2D warps lack (docs/evaluation.md, Results).
    data: str = _field("data", "scenes")
    data_weights: tuple[float, ...] = _field("data", ())  # one per --data name; () is equal weights
    data_root: str = _field("data", "")  # root folder for the disparity / flow / depth sources
    # --data depth with 16-bit PNG depth: PNG units per metre (e.g. 256 for KITTI, 5000 for
    # TUM); 0: the depth files are float (PFM / .npy), which need no scale.
    depth_scale: float = _field("data", 0.0)
    # --data photos: the photos to train on; () is sand_jax.data.photos.TRAIN_PHOTOS. "grey"
    # stands for all of GREY_PHOTOS, "train" for TRAIN_PHOTOS (e.g. --photos train,grey).
    photos: tuple[str, ...] = _field("data", ())
    kitti_root: str = _field("data", "")
    sequences: tuple[str, ...] = _field("data", ("00",))
    crop_hw: tuple[int, int] = _field("data", (160, 160))
    positives: int = _field("data", 1024)  # positives per pair (a random subset when more are available)
    min_positives: int = _field("data", 32)  # pairs with fewer are skipped (and counted)
    negatives: int = _field("mining", 10)  # negatives per positive and strategy
    # Hard-negative mining: draw this many annulus candidates per positive and strategy and
    # keep the `negatives` nearest in descriptor space. 0: the paper's uniform negatives.
    hard_negatives: int = _field("mining", 0)
    # The whole-image objective (beyond the paper; sand_jax.losses.whole_image_nce): this weight
    # times a softmax over every --whole-image-stride-th pixel of image 2 in each group's
    # annulus, added to the paper's loss. 0: the paper's loss alone.
    whole_image_weight: float = _field("mining", 0.0)
    whole_image_stride: int = _field("mining", 4)
    # One temperature per strategy (on descriptor distances); (): 0.1 for every group.
    whole_image_temperatures: tuple[float, ...] = _field("mining", ())
    # Candidates nearer than this (px) to the true match are not negatives (PCK's tolerance).
    whole_image_min_radius: float = _field("mining", 3.0)
    # The row objective of a stereo cost (beyond the paper; sand_jax.losses.row_disparity_nce):
    # this weight times a softmax of the true match over the --row-disparities disparities of its
    # row, on the similarity SGM's cost negates; rectified pairs only (--data stereo). 0: off.
    row_weight: float = _field("mining", 0.0)
    row_disparities: int = _field("mining", 64)
    row_temperature: float = _field("mining", 0.1)
    # > 0: the row objective's similarity fuses a census of this radius as one more group
    # (sand_jax.losses.census_transform), the cost SGM's "sand+census" negates, so the
    # descriptors learn what the census misses. 0: the descriptors' groups alone.
    row_census_radius: int = _field("mining", 0)
    # Strength of the photometric change between views (and, for photos, of the homography).
    augment: float = _field("data", 0.5)
    # --data photos: the homography's ranges at strength 1 (each times --augment; see
    # sand_jax.data.homography.HomographyPairs): in-plane rotation (+- degrees), the scale of
    # image 2 (log-uniform), the 2-D perspective term, an out-of-plane tilt (up to this many
    # degrees: a viewpoint change) and the illumination change (gamma, per-channel gain, a
    # smooth shading field, JPEG; 0 off).
    max_rotation_deg: float = _field("data", 20.0)
    scale_range: tuple[float, float] = _field("data", (0.75, 1.33))
    perspective: float = _field("data", 0.2)
    viewpoint_deg: float = _field("data", 0.0)
    illumination: float = _field("data", 0.0)
    # --data scenes: the share of surfaces textured with crops of the training photos.
    scene_photo_fraction: float = _field("data", 0.25)
    # Validation domains of the learning curves (model selection, train.pretrained): pairs
    # drawn with the evaluation seed from rendered scenes ("scenes"), rendered rectified stereo
    # ("stereo") and homography pairs of --validation-photos ("photos"), each with this run's
    # data settings. (): only the training source's own pairs ("train").
    validation: tuple[str, ...] = _field("run", ())
    validation_photos: str = _field("run", "")  # a folder of photos never trained on (the corpus's validation split)

    # Optimisation.
    batch_size: int = _field("optim", 1)  # image pairs per step
    devices: int = _field("run", 0)  # data-parallel devices; 0: as many local devices as divide the batch
    steps: int = _field("optim", 200)
    learning_rate: float = _field("optim", 3e-4)
    warmup_steps: int = _field("optim", 20)
    schedule: str = _field("optim", "cosine")  # cosine | constant
    final_lr_fraction: float = _field("optim", 0.1)
    grad_clip: float = _field("optim", 1.0)  # global-norm clipping; 0 (or inf) disables
    weight_decay: float = _field("optim", 0.0)
    bn_momentum: float = _field("optim", 0.9)  # Flax convention (PyTorch 0.1); the published network's
    # Compute dtype of the update step: fp32, or bf16 (bfloat16 compute, float32 master weights,
    # optimiser state, loss and batch-norm statistics).
    precision: str = _field("optim", "fp32")
    # The step's convolutions (sand_jax.nn.conv.CONV_IMPLS): custom (XLA's, the arithmetic of
    # every recorded recipe and shipped run) or onednn (float32 through oneDNN on CPUs: about
    # 10 % faster a step at 160x160 on an AVX2 CPU, docs/performance.md; other rounding).
    conv_impl: str = _field("optim", "custom")

    # Bookkeeping.
    seed: int = _field("run", 0)
    log_every: int = _field("run", 10)
    checkpoint_every: int = _field("run", 100)
    keep_checkpoints: int = _field("run", 3)
    eval_points: int = _field("run", 2000)  # positives per held-out pair in the closing evaluation (0: skip)
    # Learning curves: held-out (and training-source) AUC every this many steps, and at step 0,
    # in metrics.jsonl under "heldout". 0: only the closing evaluation.
    eval_every: int = _field("run", 50)
    tensorboard: bool = _field("run", False)
    distributed: bool = _field("run", False)  # call jax.distributed.initialize() (multi-host)
    # Multi-process by hand: all three, or none for auto-detection from the environment (SLURM,
    # ...). Only with --distributed true.
    coordinator_address: str = _field("run", "")  # HOST:PORT of process 0
    num_processes: int = _field("run", 0)  # 0: auto-detect
    process_id: int = _field("run", -1)  # -1: auto-detect
    # Seconds to wait for the coordinator and the other processes (--distributed true).
    distributed_timeout: int = _field("run", 300)
    # Input pipeline: worker processes preparing pairs (0: in this process).
    data_workers: int = _field("data", 0)

    def section(self, name: str) -> dict[str, Any]:
        """The fields of section ``name`` (one of ``SECTIONS``) and their values."""
        if name not in SECTIONS:
            raise ValueError(f"unknown config section {name!r}; choose from {SECTIONS}")
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["section"] == name}

    def step_key(self) -> "TrainConfig":
        """This config with every field the update step does not depend on (all but
        ``STEP_SECTIONS`` and ``crop_hw``) at its default: equal keys, equal compiled steps."""
        keep = {"crop_hw"} | {k for name in STEP_SECTIONS for k in self.section(name)}
        return dataclasses.replace(
            self, **{f.name: f.default for f in dataclasses.fields(self) if f.name not in keep}
        )

    @property
    def preset_spec(self) -> strategies_lib.Preset:
        return strategies_lib.preset(self.preset)

    @property
    def strategy_list(self) -> tuple[strategies_lib.Strategy, ...]:
        return tuple(parse_strategy(s) for s in self.strategies)

    @property
    def data_sources(self) -> tuple[str, ...]:
        return tuple(n.strip() for n in self.data.split(",") if n.strip())

    @property
    def group_sizes(self) -> tuple[int, ...]:
        return strategies_lib.split_channels(self.n_dims, len(self.strategies))

    def to_json(self) -> dict[str, Any]:
        return dataclass_to_json(self)


def parse_strategy(text: str) -> strategies_lib.Strategy:
    """``'G'``, ``'I'``, ``'L'`` or ``'alpha:beta'`` (``beta`` may be ``inf``)."""
    if text in strategies_lib.STRATEGIES:
        return strategies_lib.STRATEGIES[text]
    try:
        a, b = text.split(":")
        return strategies_lib.Strategy(text, float(a), float(b))
    except ValueError as e:
        raise ConfigError(
            f"strategies: {text!r} is neither one of {sorted(strategies_lib.STRATEGIES)} nor "
            f"'alpha:beta' with 0 <= alpha < beta ({e})"
        ) from None


def resolve(config: TrainConfig) -> TrainConfig:
    """Fills the preset's values into unset fields and validates the whole config."""
    try:
        spec = config.preset_spec
    except ValueError as e:
        raise ConfigError(f"preset: {e}") from None
    updates: dict[str, Any] = {}
    if config.n_dims == 0:
        updates["n_dims"] = spec.n_dims
    if not config.strategies:
        updates["strategies"] = tuple(s.name for s in spec.strategies)
    config = dataclasses.replace(config, **updates)
    if not config.margins:
        config = dataclasses.replace(
            config, margins=(strategies_lib.PAPER_MARGIN,) * len(config.strategies)
        )
    if config.whole_image_weight > 0 and not config.whole_image_temperatures:
        config = dataclasses.replace(
            config, whole_image_temperatures=(WHOLE_IMAGE_TEMPERATURE,) * len(config.strategies)
        )
    # Folders are stored absolute, so that the run names the same photos from any folder.
    photos = tuple(os.path.abspath(p) if photos_lib.is_photo_folder(p) else p for p in config.photos)
    validation_photos = os.path.abspath(config.validation_photos) if config.validation_photos else ""
    config = dataclasses.replace(config, photos=photos, validation_photos=validation_photos)
    config = _absolute_paths(config)
    validate(config)
    return config


def _absolute_paths(config: TrainConfig) -> TrainConfig:
    """``--init-from`` (the path of its MODEL), ``--data-root`` and ``--kitti-root`` stored
    absolute: the run then names the same network and data from any folder (a relative
    ``init_from`` made ``init:RUN`` load whatever that name meant in the reader's folder)."""
    return dataclasses.replace(
        config,
        init_from=absolute_spec(config.init_from),
        data_root=os.path.abspath(config.data_root) if config.data_root else "",
        kitti_root=os.path.abspath(config.kitti_root) if config.kitti_root else "",
    )


def validate(c: TrainConfig) -> None:
    """Raises :class:`ConfigError` naming the first impossible setting."""

    def need(ok: bool, field: str, why: str):
        if not ok:
            raise ConfigError(f"{field.replace('_', '-')}: {why} (got {getattr(c, field)!r})")

    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        # Non-finite floats are typos or overflows; only grad_clip has a meaning for inf (off).
        values = getattr(c, f.name)
        values = values if isinstance(values, tuple) else (values,)
        floats = hints[f.name] is float or typing.get_args(hints[f.name])[:1] == (float,)
        if floats and f.name != "grad_clip":
            need(all(math.isfinite(v) for v in values), f.name, "must be finite")
    need(0 <= c.seed < SEED_LIMIT, "seed", f"must be in [0, 2**32) ({SEED_LIMIT})")
    need(c.n_dims >= 1, "n_dims", "must be at least 1")
    if c.init_from:  # the MODEL string's grammar and bounds, before any data is built (B6)
        try:
            check_spec(c.init_from)
        except ModelSpecError as e:
            raise ConfigError(f"init-from: {e}") from None
        if c.init_from.startswith("random:"):  # its size is in the string: no network needed
            need(int(c.init_from.split(":")[1]) == c.n_dims, "init_from", f"must have the run's {c.n_dims} "
                 "descriptor channels (random:N with N = --n-dims)")
    strategies = c.strategy_list  # raises on unparsable or alpha >= beta
    need(len(strategies) >= 1, "strategies", "at least one strategy is needed")
    need(
        len(strategies) <= c.n_dims,
        "strategies",
        f"more channel groups than the {c.n_dims} descriptor channels",
    )
    need(len(c.margins) == len(strategies), "margins", f"needs one margin per strategy ({len(strategies)})")
    need(all(m > 0 for m in c.margins), "margins", "must be positive")
    names = c.data_sources
    need(len(names) >= 1 and all(n in DATA_SOURCES for n in names) and len(set(names)) == len(names),
         "data", f"must be one or more distinct names of {', '.join(DATA_SOURCES)}, comma-separated")
    need(len(c.data_weights) in (0, len(names)), "data_weights", f"needs one weight per --data name ({len(names)})")
    need(all(0 <= w < math.inf for w in c.data_weights) and (not c.data_weights or sum(c.data_weights) > 0),
         "data_weights", "must be finite, non-negative and not all zero")
    if "kitti" in names:
        need(bool(c.kitti_root), "kitti_root", "--data kitti needs --kitti-root DIR")
        need(len(c.sequences) >= 1, "sequences", "name at least one sequence")
    for name in ("disparity", "flow", "depth"):
        if name in names:
            need(bool(c.data_root), "data_root", f"--data {name} needs --data-root DIR")
    need(c.depth_scale >= 0, "depth_scale", "must be 0 (float depth files) or PNG units per metre")
    need(len(c.crop_hw) == 2 and min(c.crop_hw) >= 16, "crop_hw", "must be H,W of at least 16 px")
    need(1 <= c.positives <= MAX_POSITIVES, "positives", f"must be in 1..{MAX_POSITIVES}")
    need(0 <= c.min_positives <= c.positives, "min_positives", "must be in [0, positives]")
    need(1 <= c.negatives <= MAX_NEGATIVES, "negatives", f"must be in 1..{MAX_NEGATIVES}")
    need(c.hard_negatives == 0 or c.negatives <= c.hard_negatives <= MAX_NEGATIVES, "hard_negatives",
         f"must be 0 (off) or in --negatives..{MAX_NEGATIVES} ({c.negatives}..{MAX_NEGATIVES}: the "
         "candidates' descriptors are held in memory for every positive)")
    need(c.whole_image_weight >= 0, "whole_image_weight", "must be 0 (off) or positive")
    need(c.whole_image_stride >= 1, "whole_image_stride", "must be at least 1 px")
    need(c.whole_image_weight == 0 or 2 * c.whole_image_stride <= min(c.crop_hw), "whole_image_stride",
         f"must be at most half the smaller crop side ({min(c.crop_hw) // 2} px): fewer than 2 x 2 "
         "candidates leave the whole-image softmax nearly empty")
    need(not c.whole_image_temperatures or len(c.whole_image_temperatures) == len(strategies),
         "whole_image_temperatures", f"needs one temperature per strategy ({len(strategies)})")
    need(all(t > 0 for t in c.whole_image_temperatures), "whole_image_temperatures", "must be positive")
    need(all(MIN_WHOLE_IMAGE_TEMPERATURE <= t <= MAX_WHOLE_IMAGE_TEMPERATURE for t in c.whole_image_temperatures),
         "whole_image_temperatures",
         f"each must be in [{MIN_WHOLE_IMAGE_TEMPERATURE:g}, {MAX_WHOLE_IMAGE_TEMPERATURE:g}] (descriptor "
         f"distances are of order 1: below, logits of 1e3 times the distance and gradients growing as 1/t; "
         "above, a near-uniform softmax, an inert objective)")
    need(c.whole_image_min_radius >= 0, "whole_image_min_radius", "must be non-negative")
    need(c.row_weight >= 0 and math.isfinite(c.row_weight), "row_weight", "must be 0 (off) or positive")
    need(c.row_weight == 0 or names == ("stereo",), "row_weight",
         "needs --data stereo alone (the row objective searches the match's row: rectified pairs)")
    need(2 <= c.row_disparities <= 256, "row_disparities", "must be in 2..256")
    need(0 <= c.row_census_radius <= 3, "row_census_radius", "must be 0 (off) or 1..3")
    need(c.row_census_radius == 0 or c.row_weight > 0, "row_census_radius", "needs --row-weight above 0")
    need(MIN_WHOLE_IMAGE_TEMPERATURE <= c.row_temperature <= MAX_WHOLE_IMAGE_TEMPERATURE, "row_temperature",
         f"must be in [{MIN_WHOLE_IMAGE_TEMPERATURE:g}, {MAX_WHOLE_IMAGE_TEMPERATURE:g}] (similarities are in [-1, 1])")
    if c.whole_image_weight > 0:
        _check_whole_image_annuli(c, strategies, need)
    need(0 <= c.augment < math.inf, "augment", "must be finite and non-negative")
    need(0 <= c.max_rotation_deg <= 180, "max_rotation_deg", "must be in [0, 180] degrees")
    need(len(c.scale_range) == 2 and 0 < c.scale_range[0] <= c.scale_range[1], "scale_range",
         "must be LO,HI with 0 < LO <= HI")
    need(c.perspective >= 0, "perspective", "must be non-negative")
    need(0 <= c.viewpoint_deg * max(c.augment, 1.0) <= 75, "viewpoint_deg",
         "must be in [0, 75] degrees times --augment (a plane seen edge-on shows nothing)")
    need(c.illumination >= 0, "illumination", "must be 0 (off) or positive")
    need(0 <= c.scene_photo_fraction <= 1, "scene_photo_fraction", "must be in [0, 1]")
    need(all(v in VALIDATION_DOMAINS for v in c.validation) and len(set(c.validation)) == len(c.validation),
         "validation", f"must be distinct names of {', '.join(VALIDATION_DOMAINS)}, comma-separated")
    need(("photos" in c.validation) == bool(c.validation_photos), "validation_photos",
         "--validation photos and --validation-photos DIR go together")
    need(c.descriptor_init_scale > 0, "descriptor_init_scale", "must be positive")
    need(c.batch_size >= 1, "batch_size", "must be at least 1")
    _check_step_memory(c)
    need(c.devices >= 0 and (c.devices == 0 or c.batch_size % c.devices == 0), "devices",
         f"must be 0 (automatic) or divide the batch size {c.batch_size}")
    need(c.steps >= 1, "steps", "must be at least 1")
    need(0 < c.learning_rate < math.inf, "learning_rate", "must be finite and positive")
    need(0 <= c.warmup_steps, "warmup_steps", "must be non-negative")
    need(c.schedule in ("cosine", "constant"), "schedule", "must be cosine or constant")
    need(0 <= c.final_lr_fraction <= 1, "final_lr_fraction", "must be in [0, 1]")
    need(c.grad_clip >= 0, "grad_clip", "must be non-negative (0 or inf disables)")
    need(c.weight_decay >= 0, "weight_decay", "must be non-negative")
    need(0 <= c.bn_momentum < 1, "bn_momentum", "must be in [0, 1)")
    need(c.precision in PRECISIONS, "precision", f"must be one of {', '.join(PRECISIONS)}")
    need(c.conv_impl in CONV_IMPLS, "conv_impl", f"must be one of {', '.join(CONV_IMPLS)}")
    need(0 <= c.data_workers <= max_data_workers(), "data_workers",
         f"must be 0 (prepare pairs in this process) up to this machine's {max_data_workers()} CPUs")
    need(1 <= c.distributed_timeout <= MAX_DISTRIBUTED_TIMEOUT, "distributed_timeout",
         f"must be 1..{MAX_DISTRIBUTED_TIMEOUT} seconds")
    manual = (bool(c.coordinator_address), c.num_processes != 0, c.process_id != -1)
    need(all(manual) or not any(manual), "coordinator_address",
         "--coordinator-address, --num-processes and --process-id go together (or none: auto-detect)")
    need(not any(manual) or c.distributed, "distributed", "--coordinator-address etc. need --distributed true")
    if all(manual):
        host, _, port = c.coordinator_address.rpartition(":")
        need(bool(host) and port.isdigit() and 1 <= int(port) <= 65535, "coordinator_address",
             "must be HOST:PORT with a port in 1..65535")
        need(c.num_processes >= 1, "num_processes", "must be at least 1")
        need(0 <= c.process_id < c.num_processes, "process_id", "must be in [0, num_processes)")
    need(c.log_every >= 1, "log_every", "must be at least 1")
    need(c.checkpoint_every >= 1, "checkpoint_every", "must be at least 1")
    need(c.keep_checkpoints >= 1, "keep_checkpoints", "must be at least 1")
    need(0 <= c.eval_points <= MAX_POSITIVES, "eval_points", f"must be in 0..{MAX_POSITIVES} (0 skips)")
    need(c.eval_every >= 0, "eval_every", "must be non-negative (0 disables)")


def _check_whole_image_annuli(c: TrainConfig, strategies, need) -> None:
    """Every group's whole-image candidates lie in ``[max(alpha, min_radius), beta]`` px of its
    true match, and no two pixels of the crop are farther apart than its diagonal: a group
    whose ring is empty there has no candidate for any positive, a loss of exactly 0 (inert)."""
    diagonal = math.hypot(c.crop_hw[0] - 1, c.crop_hw[1] - 1)
    for s in strategies:
        inner, outer = max(s.alpha, c.whole_image_min_radius), min(s.beta, diagonal)
        need(inner <= outer, "whole_image_min_radius",
             f"leaves group {s.name} (annulus {s.alpha:g}..{s.beta:g} px) no candidate in a "
             f"{c.crop_hw[0]}x{c.crop_hw[1]} crop (diagonal {diagonal:.0f} px): its whole-image objective "
             "would be inert; it must be below every group's outer radius and the crop's diagonal")


def _check_step_memory(c: TrainConfig) -> None:
    """Refuses a crop and batch whose step cannot fit in this machine's memory, before anything
    is allocated or rendered (:func:`step_memory_bytes`)."""
    memory = machine_memory_bytes()
    if not memory or len(c.crop_hw) != 2:
        return
    need = step_memory_bytes(c)
    if need > memory:
        raise ConfigError(
            f"crop-hw, batch-size: a step of {c.batch_size} pair(s) of {c.crop_hw[0]}x{c.crop_hw[1]} px needs "
            f"about {need / 2**30:.1f} GiB (estimated before allocating), more than this machine's "
            f"{memory / 2**30:.1f} GiB; use a smaller --crop-hw or --batch-size"
        )


# --------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m train.main",
        description="Train a SAND feature network (default: 32D-GL on rendered 3D scenes).",
    )
    parser.add_argument("--workdir", default=None,
                        help="run directory (default: runs/<preset>-<time>); an existing run "
                             "with the same config is resumed")
    parser.add_argument("--data-cache", default=None, metavar="DIR",
                        help="keep the training source's records in DIR and reuse them in later "
                             "runs (the same records bit for bit; not part of the run's config)")
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        tp = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        bound = f"; {FIELD_HELP[f.name]}" if f.name in FIELD_HELP else ""
        parser.add_argument(flag, dest=f.name, type=field_parser(tp), default=None,
                            metavar=f.name.upper(), help=f"(default: {shown or 'from preset'}{bound})")
    return parser


# Flags of a command that are not part of the run's config (a run may be resumed with or
# without them): where it lives, and where rendered records are cached.
RUN_OPTIONS = ("workdir", "data_cache")


def parse_command(argv: list[str] | None) -> tuple[TrainConfig, str | None, dict[str, Any]]:
    """Parses flags into a resolved, validated config, the workdir (None: default) and the
    options outside the config (``data_cache``: a folder, or None)."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    values = {k: v for k, v in vars(ns).items() if k not in RUN_OPTIONS and v is not None}
    config = resolve(TrainConfig(**values))
    if ns.data_cache is not None:
        cache = Path(ns.data_cache)
        if cache.exists() and not cache.is_dir():
            raise ConfigError(f"data-cache: {cache} exists and is not a folder")
    return config, ns.workdir, {"data_cache": ns.data_cache}


def parse_args(argv: list[str] | None) -> tuple[TrainConfig, str | None]:
    """Parses flags into a resolved, validated config and the workdir (None: default)."""
    config, workdir, _ = parse_command(argv)
    return config, workdir


def from_json(data: dict[str, Any]) -> TrainConfig:
    """The config saved by :meth:`TrainConfig.to_json` (:func:`dataclass_from_json`)."""
    return dataclass_from_json(TrainConfig, data)


def dumps(config: TrainConfig) -> str:
    return json.dumps(config.to_json(), indent=2, sort_keys=True)
