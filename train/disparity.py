"""``python -m train.disparity [--task disparity|segmentation] [--features RUN_OR_PT] [--workdir DIR] ...``

Trains a cost-volume head (paper section 4) on the features of a SAND branch: the concatenation
volume at 1/4 scale, PSMNet's 3-D stacked hourglass, soft-argmin disparity with smooth-L1 (or a
class layer with cross-entropy), the three intermediate outputs weighted 0.5 / 0.7 / 1.0. The
SAND branch (a ``train.main`` run, a published PyTorch checkpoint, or random weights) is frozen
for the first ``--finetune-after`` steps, then fine-tuned at ``--feature-lr-scale`` times the
head's learning rate, as the paper schedules it (frozen 200 epochs, fine-tuned 250). Its batch
norm keeps its running statistics while fine-tuning (batches of one or two pairs would make
batch statistics noise). Sources: ``--data rendered`` (:mod:`sand_jax.data.rendered_stereo`,
exact disparity and class labels) or ``--data disparity --data-root DIR`` (the KITTI stereo
layout of :class:`sand_jax.data.DisparityPairs`: ``image_2/ image_3/ disp_occ_0/``, PNG or
PFM). With no arguments: about 20 minutes on a 2-core CPU, then a closing evaluation on
held-out rendered pairs against WTA on the same features (``RUN/evaluation.json``).

Data and keys depend only on ``(seed, step)``: the pairs of step ``s`` are records
``s * batch_size + b``, so a resumed run (the same command and ``--workdir``) continues exactly.

Exit codes: 0 done, 2 bad settings (nothing written), 3 the run stopped on a non-finite loss or
non-finite state at a checkpoint (a batch norm's running variance can overflow under a finite loss).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sand_jax.data.record import DataError
from train import rundir
from train.rundir import METRICS_FILE, TrainingError
from train.disparity_config import ConfigError, DisparityConfig, parse_args



# ----------------------------------------------------------------------------------- data


class KittiStereoCrops:
    """Random crops of a KITTI-layout stereo set with its dense left disparity.

    Pairs files with :class:`sand_jax.data.DisparityPairs`; record ``index`` reads pair
    ``index % len`` and crops ``crop_hw`` at a position drawn from ``default_rng([seed, index])``.
    Disparity 0 (KITTI PNG) or non-finite (PFM) is invalid.
    """

    def __init__(self, config: DisparityConfig) -> None:
        from sand_jax.data.dense_maps import DisparityPairs

        self.pairs = DisparityPairs(config.data_root, left_dir=config.left_dir, right_dir=config.right_dir,
                                    disparity_dir=config.disparity_dir)
        self.crop_hw = config.crop_hw

    def get(self, seed: int, index: int) -> dict[str, np.ndarray]:
        from sand_jax.data import formats

        left_path, right_path, map_path = self.pairs.paths(index)
        left, right = formats.read_image(left_path), formats.read_image(right_path)
        if map_path.lower().endswith(".png"):
            disparity, valid = formats.read_kitti_disparity(map_path)
        else:
            disparity = formats.read_pfm(map_path)
            valid = np.isfinite(disparity) & (disparity > 0)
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
        from sand_jax.data.rendered_stereo import RenderedStereo

        self.source = RenderedStereo(image_hw=config.crop_hw, max_disparity=config.data_disparity or config.max_disparity,
                                     strength=config.augment if strength is None else strength)

    def get(self, seed: int, index: int) -> dict[str, np.ndarray]:
        r = self.source.get(seed, index)
        return {"left": r.left, "right": r.right, "disparity": r.disparity, "labels": r.labels.astype(np.int32),
                "nonocc": r.nonocc}


def build_source(config: DisparityConfig):
    return RenderedPairs(config) if config.data == "rendered" else KittiStereoCrops(config)


def make_batch(source, config: DisparityConfig, step: int) -> dict[str, np.ndarray]:
    """The batch of ``step``: records ``step * batch_size + b`` of the run's seed, stacked; the
    loss's valid pixels are PSMNet's ``0 < d < max_disparity``."""
    records = [source.get(config.seed, step * config.batch_size + b) for b in range(config.batch_size)]
    batch = {k: np.stack([r[k] for r in records]) for k in ("left", "right", "disparity", "labels")}
    d = batch["disparity"]
    batch["valid"] = np.isfinite(d) & (d > 0) & (d < config.max_disparity)
    batch["disparity"] = np.where(batch["valid"], d, 0.0).astype(np.float32)
    return batch


# ------------------------------------------------------------------------------- features


def load_features(config: DisparityConfig, key) -> tuple[dict, tuple[int, ...], bool, str]:
    """``(variables, group_sizes, l2_normalize, description)`` of the SAND branch to start from."""
    import sand_jax
    from sand_jax import checkpoint, protocol

    if not config.features:
        return sand_jax.init(key, config.n_dims), (config.n_dims,), False, f"random {config.n_dims}D SAND network"
    path = Path(config.features)
    if not path.exists():
        raise ConfigError(f"features: no such run directory or checkpoint (got {config.features!r})")
    if path.is_file():
        variables = checkpoint.load_torch(path)
        n = sand_jax.n_dims_of(variables)
        return variables, (n,), False, f"published checkpoint {path}"
    variables, stored = checkpoint.load(path)
    n = sand_jax.n_dims_of(variables)
    sizes, names = protocol.channel_groups(stored, n)
    return variables, sizes, bool(stored.get("l2_normalize")), f"run {path} step {stored['step']} ({'+'.join(names) or n})"


# ------------------------------------------------------------------------------ the steps


def n_classes_of(config: DisparityConfig) -> int:
    from sand_jax.data.rendered_stereo import CLASSES

    return len(CLASSES) if config.task == "segmentation" else 0


def head_config(config: DisparityConfig) -> dict[str, Any]:
    """What :func:`sand_jax.heads.head_from_config` reads (stored with every checkpoint)."""
    return {"task": config.task, "max_disparity": config.max_disparity, "width": config.width,
            "pooling": config.pooling, "n_classes": n_classes_of(config), "skip": config.skip,
            "conv_impl": config.conv_impl, "distance_prior": config.distance_prior,
            "disparity_levels": config.disparity_levels}


def _optimizer(lr: float, clip: float):
    import optax

    parts = [optax.clip_by_global_norm(clip)] if clip > 0 else []
    return optax.chain(*parts, optax.adam(lr))


def step_key(config: DisparityConfig) -> DisparityConfig:
    """``config`` with every field the steps do not depend on (all but the model and optim
    sections and the crop size) at its default: equal keys, equal compiled steps."""
    # The loop's length and switch point are read by the loop, not traced into the steps.
    keep = ({"crop_hw"} | set(config.section("model")) | set(config.section("optim"))) - {"steps", "finetune_after"}
    return dataclasses.replace(config, **{f.name: f.default for f in dataclasses.fields(config) if f.name not in keep})


def make_steps(config: DisparityConfig, group_sizes: tuple[int, ...], l2_normalize: bool,
               compiler_options: tuple[tuple[str, Any], ...] = ()):
    """``(init_state, frozen_step, finetune_step)``; both steps are ``(state, batch) -> (state,
    metrics)``, jitted with the state donated. The frozen step takes no gradient through the
    SAND branch; the fine-tuning step updates it with its own Adam (started at fine-tuning).
    Cached: runs in one process whose configs differ only in data or bookkeeping (tests,
    resumed runs) share the compiled steps."""
    return _make_steps(step_key(config), tuple(group_sizes), bool(l2_normalize), tuple(compiler_options))


@functools.lru_cache(maxsize=4)
def _make_steps(config: DisparityConfig, group_sizes: tuple[int, ...], l2_normalize: bool,
                compiler_options: tuple[tuple[str, Any], ...]):
    import jax
    import jax.numpy as jnp
    import optax

    import sand_jax
    from sand_jax import heads

    net = heads.head_from_config(head_config(config))
    tx_head = _optimizer(config.learning_rate, config.grad_clip)
    tx_sand = _optimizer(config.learning_rate * config.feature_lr_scale, config.grad_clip)
    b = config.batch_size

    def dense_of(sand_variables, images):
        d = sand_jax.features(sand_variables, images)
        return sand_jax.normalize_groups(d, group_sizes) if l2_normalize else d

    def skip_of(f1):
        return heads.downsample_features(f1, net.downsample, pooling=net.pooling) if config.skip else None

    def init_state(key, sand_variables):
        h, w = config.crop_hw
        x = jnp.zeros((b, h, w, sum(group_sizes)), jnp.float32)
        head = heads.init_net(key, net, x, x, skip_of(x))
        return {"step": jnp.zeros((), jnp.int32), "variables": sand_variables, "head": head,
                "opt_head": tx_head.init(head["params"]), "opt_sand": tx_sand.init(sand_variables["params"])}

    def head_loss(head_params, head_stats, dense, batch):
        f1, f2 = dense[:b], dense[b:]
        out, updates = net.apply({"params": head_params, "batch_stats": head_stats}, f1, f2, skip_of(f1),
                                 train=True, mutable=["batch_stats"])
        if config.task == "disparity":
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

    def images_of(batch):
        return jnp.concatenate([batch["left"], batch["right"]], axis=0)

    def frozen_step(state, batch):
        dense = jax.lax.stop_gradient(dense_of(state["variables"], images_of(batch)))
        head = state["head"]
        (loss, (metrics, stats)), g = jax.value_and_grad(head_loss, has_aux=True)(
            head["params"], head["batch_stats"], dense, batch)
        updates, opt_head = tx_head.update(g, state["opt_head"], head["params"])
        new = {**state, "step": state["step"] + 1, "opt_head": opt_head,
               "head": {"params": optax.apply_updates(head["params"], updates), "batch_stats": stats}}
        return new, {**metrics, "loss": loss, "grad_norm": optax.tree.norm(g)}

    def finetune_step(state, batch):
        head, sand = state["head"], state["variables"]

        def full_loss(head_params, sand_params):
            dense = dense_of({"params": sand_params, "batch_stats": sand["batch_stats"]}, images_of(batch))
            return head_loss(head_params, head["batch_stats"], dense, batch)

        (loss, (metrics, stats)), (g_head, g_sand) = jax.value_and_grad(full_loss, argnums=(0, 1), has_aux=True)(
            head["params"], sand["params"])
        up_head, opt_head = tx_head.update(g_head, state["opt_head"], head["params"])
        up_sand, opt_sand = tx_sand.update(g_sand, state["opt_sand"], sand["params"])
        new = {"step": state["step"] + 1, "opt_head": opt_head, "opt_sand": opt_sand,
               "head": {"params": optax.apply_updates(head["params"], up_head), "batch_stats": stats},
               "variables": {"params": optax.apply_updates(sand["params"], up_sand), "batch_stats": sand["batch_stats"]}}
        return new, {**metrics, "loss": loss, "grad_norm": optax.tree.norm((g_head, g_sand))}

    options = dict(compiler_options) or None
    return (init_state, jax.jit(frozen_step, donate_argnums=0, compiler_options=options),
            jax.jit(finetune_step, donate_argnums=0, compiler_options=options))


# ------------------------------------------------------------------------------ run folder


def default_workdir(config: DisparityConfig) -> Path:
    return Path("runs") / f"disparity-{config.task}-{time.strftime('%Y%m%d-%H%M%S')}"


def prepare_workdir(config, workdir: Path) -> bool:
    """:func:`train.rundir.prepare_workdir` for this trainer's config."""
    return rundir.prepare_workdir(config, workdir, what="a train.disparity config")


def _fmt_time(seconds: float) -> str:
    return "--:--" if not math.isfinite(seconds) else f"{int(seconds) // 60:d}:{int(seconds) % 60:02d}"


# ------------------------------------------------------------------------------ the loop


def train_and_evaluate(
    config: DisparityConfig,
    workdir: str | os.PathLike | None = None,
    *,
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
    stop_after: int | None = None,
    source: Any = None,
    compiler_options: tuple[tuple[str, Any], ...] = (),
) -> dict[str, Any]:
    """Trains (or resumes) a run, then evaluates it on held-out rendered pairs.

    Args:
      config: a validated config.
      workdir: the run directory (default ``runs/disparity-<task>-<time>``).
      log: where progress goes.
      stop_after: stop (with a checkpoint) after this global step, as if interrupted (tests).
      source: an object with ``get(seed, index) -> {'left', 'right', 'disparity', 'labels'}``
        to train on instead of the one ``config.data`` names.
      compiler_options: XLA options for the compiled steps (tests use cheaper backend passes).

    Returns:
      ``{'workdir', 'step', 'metrics' (last logged), 'evaluation' (or None)}``.
    """
    import jax

    from sand_jax import checkpoint as ckpt
    from sand_jax import protocol

    workdir = Path(workdir) if workdir is not None else default_workdir(config)
    if source is None:
        source = build_source(config)  # data paths are checked before anything is written
    init_key, head_key = jax.random.split(jax.random.key(config.seed))
    sand_variables, group_sizes, l2, described = load_features(config, init_key)
    resumed = prepare_workdir(config, workdir)
    init_state, frozen_step, finetune_step = make_steps(config, group_sizes, l2, compiler_options)
    # Committed to the device, as a restored state is: both then hit one compiled step.
    state = jax.device_put(init_state(head_key, sand_variables), jax.devices()[0])
    mngr = ckpt.manager(workdir, keep=config.keep_checkpoints)
    start = 0
    if resumed and mngr.latest_step() is not None:
        start = int(mngr.latest_step())
        # The initial state's shardings and weak types: the restored state then hits the
        # steps' compile cache.
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding,
                                                               weak_type=a.weak_type), state)
        state = ckpt.read_step(mngr, start, abstract)
        log(f"resumed {workdir} from step {start}")
    stored_config = ckpt.checkpoint_config({**config.to_json(), **head_config(config),
                                            "group_sizes": list(group_sizes), "l2_normalize": l2}, state["variables"])
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    log(f"training a {config.task} head (width {config.width}, D {config.max_disparity}) on {described}, "
        f"'{config.data}' {config.crop_hw[0]}x{config.crop_hw[1]}, steps {start}..{config.steps} "
        f"(SAND frozen until {config.finetune_after}); run: {workdir}")
    last: dict[str, Any] = {}
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)  # renders the next batch during a step
    try:
        pending = pool.submit(make_batch, source, config, start) if start < end else None
        t0, window_t0, window = time.perf_counter(), time.perf_counter(), 0
        for step in range(start, end):
            batch = pending.result()
            pending = pool.submit(make_batch, source, config, step + 1) if step + 1 < end else None
            step_fn = frozen_step if step < config.finetune_after else finetune_step
            new_state, metrics = step_fn(state, {k: batch[k] for k in ("left", "right", "disparity", "valid", "labels")})
            host = {k: float(v) for k, v in jax.device_get(metrics).items()}
            if not math.isfinite(host["loss"]):
                raise TrainingError(f"non-finite loss ({host['loss']}) at step {step}; stopped without saving it. "
                                    f"The last good checkpoint is step {mngr.latest_step()} in {workdir}")
            state, done = new_state, step + 1
            window += 1
            if done % config.log_every == 0 or done == end:
                now = time.perf_counter()
                host.update(step=done, steps_per_second=window / max(now - window_t0, 1e-9),
                            phase="frozen" if step < config.finetune_after else "finetune")
                window_t0, window = now, 0
                with (workdir / METRICS_FILE).open("a") as f:
                    f.write(json.dumps(host) + "\n")
                rate = (done - start) / max(now - t0, 1e-9)
                shown = " ".join(f"{k} {host[k]:.3f}" for k in ("loss", "epe", "bad_3", "pixel_accuracy") if k in host)
                log(f"[{done}/{config.steps}] {host['phase']} {shown} {rate:.2f} steps/s "
                    f"ETA {_fmt_time((config.steps - done) / rate if rate > 0 else math.inf)}")
                last = host
            if (done % config.checkpoint_every == 0 or done == end) and done not in mngr.all_steps():
                # A finite loss does not mean finite state: a batch norm's running variance can
                # overflow while its normalised output (x / sqrt(inf) = 0) keeps the loss finite.
                bad = ckpt.first_non_finite(state)
                if bad is not None:
                    raise TrainingError(f"non-finite values in {bad} at step {done}; stopped without saving it. "
                                        f"The last good checkpoint is step {mngr.latest_step()} in {workdir}")
                ckpt.write_step(mngr, done, state, stored_config)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        mngr.close()
    final_step = int(jax.device_get(state["step"]))
    log(f"saved step {final_step} to {workdir / ckpt.CHECKPOINT_SUBDIR}")
    evaluation = None
    if final_step >= config.steps and config.eval_pairs > 0:
        evaluation = evaluate_rendered(jax.device_get(state), config, group_sizes, l2, seed=protocol.EVAL_SEED)
        (workdir / "evaluation.json").write_text(json.dumps(evaluation, indent=2))
        log("held-out rendered pairs: " + json.dumps(evaluation["summary"]))
    log(f"run directory: {workdir}")
    return {"workdir": str(workdir), "step": final_step, "metrics": last, "evaluation": evaluation}


def evaluate_rendered(state: dict, config: DisparityConfig, group_sizes, l2: bool, *, seed: int) -> dict[str, Any]:
    """The head (and, for disparity, WTA on the same features) on ``config.eval_pairs`` held-out
    rendered pairs of the training size (drawn with ``seed``, which training never uses)."""
    from sand_jax import heads, protocol, stereo
    from sand_jax.data.rendered_stereo import CLASSES

    source = RenderedPairs(config, strength=config.augment)
    net = heads.head_from_config(head_config(config))
    dense = protocol.dense_function(state["variables"], group_sizes=group_sizes, l2_normalize=l2)
    per_pair, confusion = [], np.zeros((len(CLASSES),) * 2, np.int64)
    for i in range(config.eval_pairs):
        r = source.get(seed, i)
        f1, f2 = dense(r["left"]), dense(r["right"])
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
