"""One fine-tuning loop for every head on a SAND branch (``train.disparity``, ``train.posenet``).

A trainer describes its task, the loop does the rest:

- :func:`load_branch`: the SAND branch named by a MODEL string (:func:`sand_jax.models.load_model_spec`:
  run directories and step folders, ``.pt``/``.pth`` files, ``random:N[:SEED]``, ``init:RUN``,
  ``pretrained:NAME``; ``random:N`` without a seed is seeded by the run's ``--seed``), or
  ``none`` (raw images) where the task allows it;
- a :class:`Head` (hashable: data of the config the steps depend on, and the task's ``init``,
  ``loss`` and ``images``) from which :func:`make_steps` builds the frozen step (no gradient
  through the SAND branch) and the fine-tuning step (the branch trained with its own Adam at
  ``feature_lr_scale`` times the head's rate, its batch norm in inference mode);
- a :class:`Task` (the run: its config, head, branch, batches, what every checkpoint's config
  carries, and the hooks ``prepare``, ``at_last_step``, ``evaluate``), which :func:`train` runs.

:func:`train` checks the run directory before its first write and never adopts another
trainer's run (:func:`train.rundir.prepare_workdir` with the task's kind), resumes from the
newest intact checkpoint (a damaged newer one is moved to ``corrupt_checkpoints/``, as
``train.main`` does: :func:`train.rundir.restore_run`), trims ``metrics.jsonl`` to the restored
step, stops on a non-finite loss (nothing of that step saved) and on non-finite state at a
checkpoint (:class:`sand_jax.checkpoint.NonFiniteStateError`), logs a progress line and a
``metrics.jsonl`` line every ``log_every`` steps, checkpoints every ``checkpoint_every`` steps
and at the end (each checkpoint's config stamped with the task's kind), and closes with the
task's evaluation (``RUN/evaluation.json``). Exit codes of the trainers: 0 done, 2 bad settings
(nothing written), 3 stopped on a non-finite loss or state.

Data and keys depend only on ``(seed, step)``: a resumed run continues exactly.
"""

from __future__ import annotations

import abc
import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
import optax

from sand_jax import checkpoint as ckpt
from sand_jax import models
from sand_jax.atomic import write_text_atomic
from train import rundir
from train.config_base import ConfigError
from train.rundir import METRICS_FILE, TrainingError, check_workdir, restore_run, trim_metrics

__all__ = ["ConfigHead", "Head", "Task", "branch_and_head_keys", "branch_groups", "describe_branch", "load_branch",
           "make_steps", "train"]

PHASES = ("frozen", "finetune")


# ------------------------------------------------------------------------------ the branch


def branch_groups(branch: models.Model | None) -> tuple[tuple[int, ...], bool]:
    """``(group_sizes, l2_normalize)`` of a head's branch (``((), False)`` for raw images)."""
    return (branch.group_sizes, branch.l2_normalize) if branch is not None else ((), False)


def describe_branch(branch: models.Model | None) -> str:
    """The branch for the log (``'raw images'`` without one)."""
    return branch.description if branch is not None else "raw images"


def branch_and_head_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(branch_key, head_key)`` of a run: ``random:N`` draws the branch with the first, the
    head is initialised with the second."""
    branch_key, head_key = jax.random.split(jax.random.key(seed))
    return branch_key, head_key


def load_branch(spec: str, key: jax.Array, *, allow_none: bool = False) -> models.Model | None:
    """The branch of the MODEL string ``spec`` (module docstring, :func:`sand_jax.models.load_model_spec`);
    ``'none'`` is no branch, None (only with ``allow_none``). ``random:N`` is drawn with ``key``
    (the run's seed), so runs of different seeds start from different random branches.

    Raises :class:`ConfigError` ``'features: ...'`` (one line) for anything unusable.
    """
    if spec == "none":
        if not allow_none:
            raise ConfigError("features: 'none' (raw images) is not an input of this head; give a MODEL")
        return None
    try:
        return models.load_model_spec(spec, random_key=key)
    except (models.ModelSpecError, ckpt.CheckpointError) as e:
        raise ConfigError(f"features: {' '.join(str(e).split())}") from None


# ------------------------------------------------------------------------------- the steps


class Head(Protocol):
    """A task's model as the compiled steps see it. Implementations are frozen dataclasses
    (hashable, equal when their fields are): :func:`make_steps` caches on them, so they must
    hold only what the steps depend on."""

    learning_rate: float
    feature_lr_scale: float
    grad_clip: float  # global-norm clipping of each optimiser's gradient; 0: none
    finetunes: bool  # whether the state carries an optimiser for the SAND branch

    def init(self, key: jax.Array, n_channels: int) -> dict:
        """``{'params', 'batch_stats'}`` of the head for ``n_channels`` input channels."""

    def loss(self, params: Any, batch_stats: Any, inputs: jax.Array, batch: dict, state: dict) -> tuple[jax.Array, tuple[dict, Any]]:
        """``(loss, (metrics, new_batch_stats))`` of the head on ``inputs`` (the branch's features
        of :meth:`images`, or ``batch['inputs']`` when the batch brings them); ``state`` gives
        the rest of the run's state (e.g. a reference pose)."""

    def images(self, batch: dict) -> jax.Array:
        """The branch's input: float ``(N, H, W, 3)`` images in [0, 1] of ``batch``."""


@dataclasses.dataclass(frozen=True)
class ConfigHead:
    """A base for :class:`Head` s built from a trainer's (step-key) config: the optimiser
    settings are the config's ``learning_rate``, ``feature_lr_scale`` and ``grad_clip`` (0 when
    it has none); the branch is fine-tuned unless a subclass says otherwise."""

    config: Any

    @property
    def learning_rate(self) -> float:
        return self.config.learning_rate

    @property
    def feature_lr_scale(self) -> float:
        return self.config.feature_lr_scale

    @property
    def grad_clip(self) -> float:
        return getattr(self.config, "grad_clip", 0.0)

    @property
    def finetunes(self) -> bool:
        return True


def _optimizer(learning_rate: float, clip: float) -> optax.GradientTransformation:
    parts = [optax.clip_by_global_norm(clip)] if clip > 0 else []
    return optax.chain(*parts, optax.adam(learning_rate))


@functools.lru_cache(maxsize=8)
def make_steps(head: Head, group_sizes: tuple[int, ...], l2_normalize: bool,
               compiler_options: tuple[tuple[str, Any], ...] = ()):
    """``(init_state, frozen_step, finetune_step)`` of ``head`` on a branch of ``group_sizes``.

    ``init_state(key, sand_variables, extra=None)`` is ``{'step', 'head', 'opt_head',
    'variables' (unless None), 'opt_sand' (when ``head.finetunes``), **extra}``. Both steps are
    ``(state, batch) -> (state, metrics)``, jitted with the state donated; ``metrics`` holds the
    head's, ``loss`` and ``grad_norm``. The frozen step takes no gradient through the branch
    (and uses ``batch['inputs']`` when the batch brings precomputed features); the fine-tuning
    step updates the branch's parameters (not its batch-norm statistics). Cached: runs whose
    heads are equal share the compiled steps."""
    tx_head = _optimizer(head.learning_rate, head.grad_clip)
    tx_sand = _optimizer(head.learning_rate * head.feature_lr_scale, head.grad_clip)
    group_sizes, l2_normalize = tuple(group_sizes), bool(l2_normalize)

    def init_state(key, sand_variables, extra=None):
        n_channels = sum(group_sizes) if sand_variables is not None else 3
        variables = head.init(key, n_channels)
        h = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        state = {"step": jnp.zeros((), jnp.int32), "head": h, "opt_head": tx_head.init(h["params"]), **(extra or {})}
        if sand_variables is not None:
            state["variables"] = sand_variables
        if head.finetunes:
            if sand_variables is None:
                raise ValueError("a head that fine-tunes needs a SAND branch")
            state["opt_sand"] = tx_sand.init(sand_variables["params"])
        return state

    def frozen_inputs(state, batch):
        if "inputs" in batch:
            return batch["inputs"]
        images = head.images(batch)
        if "variables" not in state:
            return images
        return jax.lax.stop_gradient(models.dense(state["variables"], images, group_sizes=group_sizes,
                                                       l2_normalize=l2_normalize))

    def frozen_step(state, batch):
        h = state["head"]
        (loss, (metrics, stats)), g = jax.value_and_grad(head.loss, has_aux=True)(
            h["params"], h["batch_stats"], frozen_inputs(state, batch), batch, state)
        updates, opt_head = tx_head.update(g, state["opt_head"], h["params"])
        new = {**state, "step": state["step"] + 1, "opt_head": opt_head,
               "head": {"params": optax.apply_updates(h["params"], updates), "batch_stats": stats}}
        return new, {**metrics, "loss": loss, "grad_norm": optax.tree.norm(g)}

    def finetune_step(state, batch):
        h, sand = state["head"], state["variables"]

        def full_loss(head_params, sand_params):
            d = models.dense({"params": sand_params, "batch_stats": sand["batch_stats"]}, head.images(batch),
                             group_sizes=group_sizes, l2_normalize=l2_normalize)
            return head.loss(head_params, h["batch_stats"], d, batch, state)

        (loss, (metrics, stats)), (g_head, g_sand) = jax.value_and_grad(full_loss, argnums=(0, 1), has_aux=True)(
            h["params"], sand["params"])
        up_head, opt_head = tx_head.update(g_head, state["opt_head"], h["params"])
        up_sand, opt_sand = tx_sand.update(g_sand, state["opt_sand"], sand["params"])
        new = {**state, "step": state["step"] + 1, "opt_head": opt_head, "opt_sand": opt_sand,
               "head": {"params": optax.apply_updates(h["params"], up_head), "batch_stats": stats},
               "variables": {"params": optax.apply_updates(sand["params"], up_sand), "batch_stats": sand["batch_stats"]}}
        return new, {**metrics, "loss": loss, "grad_norm": optax.tree.norm((g_head, g_sand))}

    options = dict(compiler_options) or None
    return (init_state, jax.jit(frozen_step, donate_argnums=0, compiler_options=options),
            jax.jit(finetune_step, donate_argnums=0, compiler_options=options))


# -------------------------------------------------------------------------------- the task


class Task(abc.ABC):
    """One run of a head: what :func:`train` needs beyond the compiled steps. Trainers subclass
    it, give :meth:`batch` and override the hooks they need.

    Attributes:
      kind: the run kind stamped into ``config.json`` and every checkpoint
        (:data:`sand_jax.checkpoint.RUN_KINDS`).
      config: the trainer's frozen config dataclass (the loop reads ``steps``, ``seed``,
        ``log_every``, ``checkpoint_every``, ``keep_checkpoints`` and ``to_json()``).
      head: the :class:`Head` of the steps.
      branch: the SAND branch (:func:`load_branch`; None: raw images).
      finetune_from: the first fine-tuning step (``config.steps``: never).
      stored: keys added to every checkpoint's config (what a reader needs to rebuild the head).
      extra_state: arrays added to the initial state (e.g. a reference pose).
      shown: metric keys on the progress line.
      what: the refusal's name of the config (``'a train.disparity config'``).
    """

    kind: str = ""
    what: str = ""
    shown: tuple[str, ...] = ("loss",)

    def __init__(self, config: Any, head: Head, branch: models.Model | None, *, finetune_from: int,
                 stored: dict[str, Any] | None = None, extra_state: dict[str, Any] | None = None) -> None:
        if self.kind not in ckpt.RUN_KINDS or self.kind == "sand":
            raise ValueError(f"a fine-tuning task's kind is one of {ckpt.RUN_KINDS[1:]}; got {self.kind!r}")
        if not 0 <= finetune_from <= config.steps:
            raise ValueError(f"finetune_from must be in [0, steps = {config.steps}]; got {finetune_from}")
        if finetune_from < config.steps and not head.finetunes:
            raise ValueError("fine-tuning steps need a head whose state carries the branch's optimiser")
        self.config, self.head, self.branch, self.finetune_from = config, head, branch, int(finetune_from)
        self.stored = dict(stored or {})
        self.extra_state = dict(extra_state or {})

    def phase(self, step: int) -> str:
        """``'frozen'`` or ``'finetune'``: the step that step ``step`` runs."""
        return "finetune" if step >= self.finetune_from else "frozen"

    def describe(self) -> str:
        """What is trained, for the opening log line."""
        return f"a {self.kind} head on {describe_branch(self.branch)}"

    @abc.abstractmethod
    def batch(self, step: int, phase: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(arrays, stats)`` of ``step`` (a pure function of the run's seed and ``step``): the
        step's batch, and counts of skipped records (``{'skipped_...': n}``, totalled into
        ``metrics.jsonl``) and ``'errors'`` messages."""

    def prepare(self, start: int) -> None:
        """Called once before the first step (``start``: the restored step)."""

    def at_last_step(self, state: dict, phase: str) -> dict:
        """The state stored after the last step (``phase``: the phase that step ran)."""
        return state

    def evaluate(self, state: dict, seconds: dict[str, float]) -> dict[str, Any] | None:
        """The closing evaluation of the finished host ``state`` (``{'summary': ...}``), or None;
        ``seconds``: the loop's timings."""
        return None


# -------------------------------------------------------------------------------- the loop


def _progress_line(task: Task, done: int, start: int, host: dict[str, Any], elapsed: float) -> str:
    steps = task.config.steps
    rate = (done - start) / max(elapsed, 1e-9)
    width = 20
    filled = int(width * done / steps)
    shown = " ".join(f"{k} {host[k]:.4g}" for k in task.shown if k in host)
    eta = rundir.fmt_time((steps - done) / rate if rate > 0 else math.inf)
    return f"[{'#' * filled}{'.' * (width - filled)}] {done}/{steps} {host['phase']} {shown} {rate:.2f} steps/s ETA {eta}"


def _write_json(path: Path, value: Any) -> None:
    write_text_atomic(path, json.dumps(value, indent=2))


def train(
    task: Task,
    workdir: str | os.PathLike,
    *,
    log: Callable[[str], None],
    stop_after: int | None = None,
    compiler_options: tuple[tuple[str, Any], ...] = (),
) -> dict[str, Any]:
    """Trains (or resumes) ``task`` in ``workdir``, then evaluates it (module docstring).

    Args:
      task: a :class:`Task` whose data and branch were checked (nothing is written before
        this call; the workdir is checked first here).
      workdir: the run directory.
      log: where progress goes.
      stop_after: stop (with a checkpoint) after this global step, as if interrupted (tests).
      compiler_options: XLA options for the compiled steps.

    Returns:
      ``{'workdir', 'step', 'metrics' (last logged), 'evaluation' (or None)}``.
    """
    config, branch = task.config, task.branch
    workdir = Path(workdir)
    check_workdir(workdir)
    resumed = rundir.prepare_workdir(config, workdir, what=task.what, kind=task.kind)
    group_sizes, l2_normalize = branch_groups(branch)
    sand_variables = branch.variables if branch is not None else None
    init_state, frozen_step, finetune_step = make_steps(task.head, group_sizes, l2_normalize, tuple(compiler_options))
    _, head_key = branch_and_head_keys(config.seed)
    # Committed to the device, as a restored state is: both then hit one compiled step.
    state = jax.device_put(init_state(head_key, sand_variables, task.extra_state), jax.devices()[0])
    start = 0
    if resumed:
        # The initial state's shardings and weak types: the restored state hits the steps' cache.
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding,
                                                               weak_type=a.weak_type), state)
        start, restored, _ = restore_run(workdir, abstract, log)
        if restored is not None:
            state = restored
            log(f"resumed {workdir} from step {start}")
        trim_metrics(workdir / METRICS_FILE, start)
    task.prepare(start)
    stored = ckpt.checkpoint_config({**config.to_json(), **task.stored, "group_sizes": list(group_sizes),
                                     "l2_normalize": l2_normalize}, sand_variables, kind=task.kind)
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    frozen_until = min(task.finetune_from, config.steps)
    log(f"training {task.describe()}, steps {start}..{config.steps}"
        + (f" (SAND frozen until {frozen_until})" if frozen_until < config.steps else "") + f"; run: {workdir}")
    mngr = ckpt.manager(workdir, keep=config.keep_checkpoints)
    last: dict[str, Any] = {}
    totals: dict[str, int] = {}
    t_train = time.perf_counter()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)  # prepares the next batch during a step

    def stopped(what: str) -> TrainingError:
        latest = mngr.latest_step()
        kept = (f"The last good checkpoint is step {latest} in {workdir}" if latest is not None
                else f"No checkpoint of {workdir} was saved yet")
        return TrainingError(f"{what}; stopped without saving it. {kept}")

    try:
        pending = pool.submit(task.batch, start, task.phase(start)) if start < end else None
        t0 = window_t0 = time.perf_counter()
        window = 0
        for step in range(start, end):
            arrays, stats = pending.result()
            pending = pool.submit(task.batch, step + 1, task.phase(step + 1)) if step + 1 < end else None
            for message in stats.get("errors", ()):
                log(f"step {step}: skipped a record: {message}")
            for k, v in stats.items():
                if k != "errors":
                    totals[k] = totals.get(k, 0) + int(v)
            phase = task.phase(step)
            new_state, metrics = (frozen_step if phase == "frozen" else finetune_step)(state, arrays)
            host = {k: float(v) for k, v in jax.device_get(metrics).items()}
            if not math.isfinite(host["loss"]):
                raise stopped(f"non-finite loss ({host['loss']}) at step {step}")
            state, done = new_state, step + 1
            window += 1
            if done % config.log_every == 0 or done == end:
                now = time.perf_counter()
                host.update(step=done, steps_per_second=window / max(now - window_t0, 1e-9), phase=phase, **totals)
                window_t0, window = now, 0
                with (workdir / METRICS_FILE).open("a") as f:
                    f.write(json.dumps(host) + "\n")
                log(_progress_line(task, done, start, host, now - t0))
                last = host
            if done == config.steps:
                state = task.at_last_step(state, phase)
            if (done % config.checkpoint_every == 0 or done == end) and done not in mngr.all_steps():
                try:
                    ckpt.write_step(mngr, done, state, stored)
                except ckpt.NonFiniteStateError as e:
                    # A finite loss can hide an overflowed batch-norm variance (x / sqrt(inf) = 0).
                    raise stopped(e.problem) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        mngr.close()
    t_train = time.perf_counter() - t_train
    final_step = int(jax.device_get(state["step"]))
    log(f"saved step {final_step} to {workdir / ckpt.CHECKPOINT_SUBDIR}")
    evaluation = None
    if final_step >= config.steps:
        evaluation = task.evaluate(jax.device_get(state), {"training": t_train})
        if evaluation is not None:
            _write_json(workdir / "evaluation.json", evaluation)
            log("evaluation: " + json.dumps(evaluation["summary"]))
    log(f"run directory: {workdir}")
    return {"workdir": str(workdir), "step": final_step, "metrics": last, "evaluation": evaluation}
