"""``python -m train.disparity [--task disparity|segmentation] [--features MODEL] [--workdir DIR] ...``

Trains a cost-volume head (paper section 4) on the features of a SAND branch: the concatenation
volume at 1/4 scale, PSMNet's 3-D stacked hourglass, soft-argmin disparity with smooth-L1 (or a
class layer with cross-entropy), the three intermediate outputs weighted 0.5 / 0.7 / 1.0. The
SAND branch (a MODEL: a ``train.main`` run, a published or shipped checkpoint, random weights) is frozen
for the first ``--finetune-after`` steps, then fine-tuned at ``--feature-lr-scale`` times the
head's learning rate, as the paper schedules it (frozen 200 epochs, fine-tuned 250). Its batch
norm keeps its running statistics while fine-tuning (batches of one or two pairs would make
batch statistics noise). Sources: ``--data rendered`` (:mod:`sand_jax.data.rendered_stereo`,
exact disparity and class labels) or ``--data disparity --data-root DIR`` (the KITTI stereo
layout of :class:`sand_jax.data.DisparityPairs`: ``image_2/ image_3/ disp_occ_0/``, PNG or
PFM). With no arguments: about 20 minutes on a 2-core CPU, then a closing evaluation on
held-out rendered pairs against WTA on the same features (``RUN/evaluation.json``).

``--features`` is any MODEL (:mod:`sand_jax.models`; ``""``: ``random:--n-dims`` seeded by
``--seed``). The loop (resume from the newest intact checkpoint, metrics, guards, checkpoints)
is :mod:`train.finetune`'s; this module is the task: the data, the head, its loss and the
closing evaluation.

Data and keys depend only on ``(seed, step)``: the pairs of step ``s`` are records
``s * batch_size + b``, so a resumed run (the same command and ``--workdir``) continues exactly.
A record that cannot be read (a corrupt or mismatched pair) or whose crop has no valid disparity
pixel is replaced by the next candidate of a deterministic sequence (as ``train.main`` does,
:func:`sand_jax.data.sampling.candidate_index`) and counted in ``metrics.jsonl``; the first
record is checked before anything is written, so data that yields none is refused (exit 2).

Exit codes: 0 done, 2 bad settings or data (nothing written), 3 the run stopped on a non-finite
loss or non-finite state at a checkpoint (a batch norm's running variance can overflow under a
finite loss).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from sand_jax import heads, models, stereo

from sand_jax.evaluation import protocol
from sand_jax.data import formats
from sand_jax.data.dense_maps import DisparityPairs, read_disparity
from sand_jax.data.sampling import candidate_index
from sand_jax.data.record import DataError
from sand_jax.data.rendered_stereo import CLASSES, RenderedStereo
from train import finetune, rundir
from train.disparity_config import ConfigError, DisparityConfig, parse_args
from train.rundir import METRICS_FILE, TrainingError  # noqa: F401 (re-exported)

MAX_CANDIDATES = 16  # records tried for one batch slot before the data is declared unusable


# ----------------------------------------------------------------------------------- data


class KittiStereoCrops:
    """Random crops of a KITTI-layout stereo set with its dense left disparity.

    Pairs files with :class:`sand_jax.data.DisparityPairs`; record ``index`` reads pair
    ``index % len`` and crops ``crop_hw`` at a position drawn from ``default_rng([seed, index])``.
    Disparity 0 (KITTI PNG) or non-finite (PFM) is invalid.
    """

    def __init__(self, config: DisparityConfig) -> None:
        self.pairs = DisparityPairs(config.data_root, left_dir=config.left_dir, right_dir=config.right_dir,
                                    disparity_dir=config.disparity_dir)
        self.crop_hw = config.crop_hw

    def get(self, seed: int, index: int) -> dict[str, np.ndarray]:
        left_path, right_path, map_path = self.pairs.paths(index)
        left, right = formats.read_image(left_path), formats.read_image(right_path)
        disparity, valid = read_disparity(map_path)
        h, w = self.crop_hw
        if left.shape != right.shape or disparity.shape != left.shape[:2] or left.shape[0] < h or left.shape[1] < w:
            raise DataError(f"{left_path}: images {left.shape}, {right.shape} and map {disparity.shape} "
                            f"must agree and be at least the crop {self.crop_hw}")
        rng = np.random.default_rng([seed, index])
        y0, x0 = int(rng.integers(0, left.shape[0] - h + 1)), int(rng.integers(0, left.shape[1] - w + 1))
        crop = lambda a: a[y0:y0 + h, x0:x0 + w]  # noqa: E731
        return {"left": crop(left), "right": crop(right), "disparity": np.where(crop(valid), crop(disparity), np.inf),
                "labels": np.full((h, w), 255, np.int32)}


class RenderedPairs:
    """:class:`sand_jax.data.rendered_stereo.RenderedStereo` records as training examples."""

    def __init__(self, config: DisparityConfig, *, strength: float | None = None) -> None:
        self.source = RenderedStereo(image_hw=config.crop_hw, max_disparity=config.data_disparity or config.max_disparity,
                                     strength=config.augment if strength is None else strength)

    def get(self, seed: int, index: int) -> dict[str, np.ndarray]:
        r = self.source.get(seed, index)
        return {"left": r.left, "right": r.right, "disparity": r.disparity, "labels": r.labels.astype(np.int32),
                "nonocc": r.nonocc}


def build_source(config: DisparityConfig):
    return RenderedPairs(config) if config.data == "rendered" else KittiStereoCrops(config)


def usable_record(source, config: DisparityConfig, index: int, stats: dict[str, Any]) -> dict[str, np.ndarray]:
    """The record used for batch slot ``index``: the first candidate
    (:func:`sand_jax.data.sampling.candidate_index`) that reads and, for ``--task disparity``,
    has a valid pixel ``0 < d < max_disparity``. Skips are counted in ``stats``
    (``skipped_corrupt``, ``skipped_no_valid``, ``errors``). Raises :class:`DataError` (one
    line) when none of :data:`MAX_CANDIDATES` is usable."""
    corrupt = no_valid = 0
    last = ""
    for attempt in range(MAX_CANDIDATES):
        candidate = candidate_index(config.seed, index, attempt)
        try:
            record = source.get(config.seed, candidate)
        except DataError as e:
            corrupt += 1
            last = str(e)
            stats["errors"].append(f"record {candidate}: {e}")
            continue
        d = np.asarray(record["disparity"])
        with np.errstate(invalid="ignore"):
            if config.task == "disparity" and not np.any(np.isfinite(d) & (d > 0) & (d < config.max_disparity)):
                no_valid += 1
                continue
        stats["skipped_corrupt"] += corrupt
        stats["skipped_no_valid"] += no_valid
        return record
    why = [f"{corrupt} could not be read" + (f" (last: {last})" if corrupt else "")]
    if no_valid:
        why.append(f"{no_valid} have no valid disparity pixel (0 < d < {config.max_disparity}) in the crop")
    raise DataError(f"no usable pair for record {index} after {MAX_CANDIDATES} candidates: {'; '.join(why)}")


def new_stats() -> dict[str, Any]:
    return {"skipped_corrupt": 0, "skipped_no_valid": 0, "errors": []}


def make_batch(source, config: DisparityConfig, step: int, stats: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """The batch of ``step``: the usable records (:func:`usable_record`) of slots
    ``step * batch_size + b`` of the run's seed, stacked; the loss's valid pixels are PSMNet's
    ``0 < d < max_disparity``. Skips are counted in ``stats``."""
    stats = new_stats() if stats is None else stats
    records = [usable_record(source, config, step * config.batch_size + b, stats) for b in range(config.batch_size)]
    batch = {k: np.stack([r[k] for r in records]) for k in ("left", "right", "disparity", "labels")}
    d = batch["disparity"]
    with np.errstate(invalid="ignore"):
        batch["valid"] = np.isfinite(d) & (d > 0) & (d < config.max_disparity)
    batch["disparity"] = np.where(batch["valid"], d, 0.0).astype(np.float32)
    return batch


def check_source(source, config: DisparityConfig) -> None:
    """Reads the first batch slot's record as training will: data that yields no usable record
    is a :class:`ConfigError` before anything is written."""
    try:
        usable_record(source, config, 0, new_stats())
    except DataError as e:
        raise ConfigError(f"data ({config.data}): {e}") from None


# ------------------------------------------------------------------------------- the head


def load_features(config: DisparityConfig, key) -> models.Model:
    """The SAND branch to start from: ``--features`` (``""``: ``random:--n-dims``, drawn with
    ``key``)."""
    return finetune.load_branch(config.features or f"random:{config.n_dims}", key)


def n_classes_of(config: DisparityConfig) -> int:
    return len(CLASSES) if config.task == "segmentation" else 0


def head_config(config: DisparityConfig) -> dict[str, Any]:
    """What :func:`sand_jax.heads.head_from_config` reads (stored with every checkpoint)."""
    return {"task": config.task, "max_disparity": config.max_disparity, "width": config.width,
            "pooling": config.pooling, "n_classes": n_classes_of(config), "skip": config.skip,
            "conv_impl": config.conv_impl, "distance_prior": config.distance_prior,
            "disparity_levels": config.disparity_levels}


def step_key(config: DisparityConfig) -> DisparityConfig:
    """``config`` with every field the steps do not depend on (all but the model and optim
    sections and the crop size) at its default: equal keys, equal compiled steps."""
    # The loop's length and switch point are read by the loop, not traced into the steps; the
    # branch enters them through its group sizes and the arrays' shapes, not its name.
    keep = ({"crop_hw"} | set(config.section("model")) | set(config.section("optim"))) - {
        "steps", "finetune_after", "features", "n_dims"}
    return dataclasses.replace(config, **{f.name: f.default for f in dataclasses.fields(config) if f.name not in keep})


@dataclasses.dataclass(frozen=True)
class CostVolumeHead(finetune.ConfigHead):
    """The cost-volume head as :func:`train.finetune.make_steps` sees it (a
    :class:`train.finetune.Head`): built from a :func:`step_key` config. The batch holds
    ``left``, ``right`` ``(B, H, W, 3)``, ``disparity`` and ``valid`` ``(B, H, W)`` and ``labels``
    ``(B, H, W)``; the branch's input stacks the left views over the right ones."""

    config: DisparityConfig

    @functools.cached_property
    def net(self):
        return heads.head_from_config(head_config(self.config))

    def _skip(self, f1):
        return heads.downsample_features(f1, self.net.downsample, pooling=self.net.pooling) if self.config.skip else None

    def init(self, key, n_channels: int) -> dict:
        h, w = self.config.crop_hw
        x = jnp.zeros((self.config.batch_size, h, w, n_channels), jnp.float32)
        return heads.init_net(key, self.net, x, x, self._skip(x))

    def images(self, batch):
        return jnp.concatenate([batch["left"], batch["right"]], axis=0)

    def loss(self, params, batch_stats, inputs, batch, state):
        b = self.config.batch_size
        f1, f2 = inputs[:b], inputs[b:]
        out, updates = self.net.apply({"params": params, "batch_stats": batch_stats}, f1, f2, self._skip(f1),
                                      train=True, mutable=["batch_stats"])
        if self.config.task == "disparity":
            loss = heads.disparity_loss(out, batch["disparity"], batch["valid"])
            err = jnp.abs(out[-1] - batch["disparity"])
            n = jnp.maximum(batch["valid"].sum(), 1)
            metrics = {"epe": jnp.where(batch["valid"], err, 0).sum() / n,
                       "bad_3": 100.0 * jnp.where(batch["valid"], err > 3, False).sum() / n}
        else:
            loss = heads.segmentation_loss(out, batch["labels"])
            labelled = batch["labels"] != heads.IGNORE_LABEL
            hit = (jnp.argmax(out[-1], axis=-1) == batch["labels"]) & labelled
            metrics = {"pixel_accuracy": 100.0 * hit.sum() / jnp.maximum(labelled.sum(), 1)}
        return loss, (metrics, updates["batch_stats"])


def make_steps(config: DisparityConfig, group_sizes: tuple[int, ...], l2_normalize: bool,
               compiler_options: tuple[tuple[str, Any], ...] = ()):
    """``(init_state, frozen_step, finetune_step)`` of :func:`train.finetune.make_steps` for this
    config's head (``init_state(key, sand_variables)``; the steps take the batches of
    :func:`make_batch` restricted to ``left, right, disparity, valid, labels``)."""
    return finetune.make_steps(CostVolumeHead(step_key(config)), tuple(group_sizes), bool(l2_normalize),
                               tuple(compiler_options))


# -------------------------------------------------------------------------------- the task


BATCH_KEYS = ("left", "right", "disparity", "valid", "labels")


class DisparityTask(finetune.Task):
    """A ``train.disparity`` run for :func:`train.finetune.train`."""

    kind = "disparity"
    what = "a train.disparity config"
    shown = ("loss", "epe", "bad_3", "pixel_accuracy")

    def __init__(self, config: DisparityConfig, source, branch: models.Model) -> None:
        super().__init__(config, CostVolumeHead(step_key(config)), branch, finetune_from=config.finetune_after,
                         stored=head_config(config))
        self.source = source

    def describe(self) -> str:
        c = self.config
        return (f"a {c.task} head (width {c.width}, D {c.max_disparity}) on {self.branch.description}, "
                f"'{c.data}' {c.crop_hw[0]}x{c.crop_hw[1]}")

    def batch(self, step: int, phase: str):
        stats = new_stats()
        batch = make_batch(self.source, self.config, step, stats)
        return {k: batch[k] for k in BATCH_KEYS}, stats

    def evaluate(self, state: dict, seconds: dict[str, float]) -> dict[str, Any] | None:
        if self.config.eval_pairs <= 0:
            return None
        return evaluate_rendered(state, self.config, self.branch.group_sizes, self.branch.l2_normalize,
                                 seed=protocol.EVAL_SEED)


def default_workdir(config: DisparityConfig) -> Path:
    return Path("runs") / f"disparity-{config.task}-{time.strftime('%Y%m%d-%H%M%S')}"


def prepare_workdir(config, workdir: Path) -> bool:
    """:func:`train.rundir.prepare_workdir` for this trainer's config and kind."""
    return rundir.prepare_workdir(config, workdir, what=DisparityTask.what, kind=DisparityTask.kind)


def train_and_evaluate(config: DisparityConfig, workdir: str | os.PathLike | None = None, *,
                       log: Callable[[str], None] = lambda s: print(s, file=sys.stderr), stop_after: int | None = None,
                       source: Any = None, compiler_options: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """Trains (or resumes) a run of the validated ``config`` in ``workdir`` (default
    ``runs/disparity-<task>-<time>``), then evaluates it on held-out rendered pairs;
    ``source``: an object with ``get(seed, index) -> {'left', 'right', 'disparity', 'labels'}``
    to train on instead of the one ``config.data`` names. The rest as :func:`train.finetune.train`
    (which returns ``{'workdir', 'step', 'metrics', 'evaluation'}``)."""
    workdir = Path(workdir) if workdir is not None else default_workdir(config)
    rundir.check_workdir(workdir)  # first: a workdir that cannot be written is refused before any work
    if source is None:
        source = build_source(config)  # data paths are checked before anything is written
    check_source(source, config)
    branch = load_features(config, finetune.branch_and_head_keys(config.seed)[0])
    return finetune.train(DisparityTask(config, source, branch), workdir, log=log, stop_after=stop_after,
                          compiler_options=compiler_options)


def evaluate_rendered(state: dict, config: DisparityConfig, group_sizes, l2: bool, *, seed: int) -> dict[str, Any]:
    """The head (and, for disparity, WTA on the same features) on ``config.eval_pairs`` held-out
    rendered pairs of the training size (drawn with ``seed``, which training never uses)."""
    source = RenderedPairs(config, strength=config.augment)
    net = heads.head_from_config(head_config(config))
    model = models.Model.from_variables(state["variables"], group_sizes=group_sizes, l2_normalize=l2)
    per_pair, confusion = [], np.zeros((len(CLASSES),) * 2, np.int64)
    for i in range(config.eval_pairs):
        r = source.get(seed, i)
        f1, f2 = model.dense(r["left"]), model.dense(r["right"])
        out = heads.predict(net, state["head"], f1, f2, skip=config.skip)
        if config.task == "disparity":
            gt = r["disparity"]
            valid = np.isfinite(gt) & (gt < config.max_disparity)
            wta = stereo.wta_disparity(f1, f2, max_disparity=config.max_disparity).disparity
            per_pair.append({"head": heads.disparity_scores(out, gt, valid), "wta": heads.disparity_scores(wta, gt, valid)})
        else:
            confusion += heads.confusion_matrix(np.argmax(out, -1), r["labels"], len(CLASSES))
    if config.task == "disparity":
        summary = {m: {k: float(np.mean([p[m][k] for p in per_pair])) for k in per_pair[0][m]} for m in ("head", "wta")}
        return {"pairs": per_pair, "summary": summary}
    per_class, miou = heads.iou(confusion)
    return {"summary": {"miou": miou}, "per_class_iou": dict(zip(CLASSES, map(float, per_class)))}


def main(argv: list[str] | None = None) -> int:
    return rundir.exit_status(lambda: train_and_evaluate(*parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
