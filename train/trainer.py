"""``train_and_evaluate(config, workdir)``: the training loop as a library function.

Data order and PRNG keys depend only on ``(seed, step)``: the batch of step ``s`` is built from
global sample indices ``s * batch_size + b`` and the step's key is the seed key with ``s``
folded in. Resuming from a checkpoint of step ``k`` therefore continues exactly as the
uninterrupted run would have; the input pipeline's iterator state is saved with every
checkpoint and restored with it.

Several processes (``--distributed true``): each prepares only the rows of the global batch its
own devices hold (``sand_jax.data.pipeline``) and contributes them with
``jax.make_array_from_process_local_data``; process 0 alone writes ``config.json``,
``metrics.jsonl``, TensorBoard events, the learning curves and the closing evaluation, every
process takes part in the Orbax checkpoints (which process 0's primary host writes, the data
iterator states one file per process) and every process restores them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from sand_jax import checkpoint as ckpt
from sand_jax import models
from sand_jax.evaluation import protocol
from sand_jax.data.sampling import usable_record
from sand_jax.data.pipeline import Pipeline
from sand_jax.data.record import DataError
from train import heldout
from train import step as step_lib
from train.config import ConfigError, TrainConfig
from train.data import build_training_source, validation_sources
from train.rundir import (METRICS_FILE, TrainingError, check_workdir, fmt_time, prepare_workdir, restore_run,
                          trim_metrics)


def default_workdir(config: TrainConfig) -> Path:
    return Path("runs") / f"{config.preset}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_source(source: Any, config: TrainConfig) -> None:
    """Reads the first sample's record as training will: a source that yields no usable record
    (every candidate unreadable, too small for the crop, or without enough matches) is a
    :class:`ConfigError` before the run directory is written."""
    try:
        usable_record(source, config.seed, 0, min_positives=config.min_positives)
    except DataError as e:
        raise ConfigError(f"data ({config.data}): {e}") from None


def require_optional_dependencies(config: TrainConfig) -> None:
    if config.tensorboard:
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            raise ConfigError(
                "tensorboard: event files need tensorboardX: pip install 'sand-jax[tensorboard]'"
            ) from None


def choose_devices(config: TrainConfig) -> int:
    """``config.devices``, or the most devices that divide the batch (split evenly over them).
    With several processes every device of every process is used (each process must hold
    part of the batch), so the batch must split over all of them."""
    available = jax.device_count()
    if jax.process_count() > 1:
        if config.batch_size % available or config.devices not in (0, available):
            raise ConfigError(
                f"batch-size: {jax.process_count()} processes with {available} devices in all need "
                f"a batch that splits over all of them (a multiple of {available}; got "
                f"--batch-size {config.batch_size}, --devices {config.devices})"
            )
        return available
    if config.devices:
        if config.devices > available:
            raise ConfigError(f"devices: {config.devices} requested, {available} available")
        return config.devices
    n = available
    while config.batch_size % n:
        n -= 1
    return n


def wait_for_coordinator(address: str, timeout: float, *, poll: float = 0.5) -> None:
    """Waits up to ``timeout`` seconds for a TCP listener at ``address`` (``HOST:PORT``, the
    coordinator of ``--distributed true``); raises :class:`ConfigError` naming it otherwise."""
    host, _, port = address.rpartition(":")
    deadline = time.monotonic() + timeout
    last = None
    while True:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=min(poll * 4, timeout)):
                return
        except OSError as e:
            last = e
        if time.monotonic() >= deadline:
            raise ConfigError(
                f"coordinator-address: nothing answered at {address} within --distributed-timeout "
                f"{timeout:g} s ({type(last).__name__}: {last}); start process 0 first"
            )
        time.sleep(poll)


def initialize_distributed(config: TrainConfig) -> None:
    """``jax.distributed.initialize`` for ``--distributed true``: with the coordinator, process
    count and id of the flags when they are given, else detected from the environment (SLURM,
    Cloud TPU, ...). On CPUs the processes' collectives use gloo (JAX's default)."""
    if not config.distributed or jax.distributed.is_initialized():  # once per process
        return
    manual = {}
    if config.coordinator_address:
        manual = dict(coordinator_address=config.coordinator_address,
                      num_processes=config.num_processes, process_id=config.process_id)
        if config.process_id != 0:
            # JAX's client aborts the process (SIGABRT, a C++ stack) when the coordinator never
            # answers; a plain TCP probe first turns that into one line after a stated wait.
            wait_for_coordinator(config.coordinator_address, config.distributed_timeout)
    try:
        jax.distributed.initialize(**manual, initialization_timeout=config.distributed_timeout)
    except (RuntimeError, ValueError) as e:  # no coordinator found, or a bad address
        raise ConfigError(f"distributed: jax.distributed.initialize() failed: {' '.join(str(e).split())[:300]}") from None


def process_rows(sharding, batch_size: int) -> tuple[int, int]:
    """``(lo, hi)``: the rows of the global batch that this process's devices hold under the
    batch ``sharding`` (all rows in one process)."""
    spans = sorted(
        (index[0].start or 0, batch_size if index[0].stop is None else index[0].stop)
        for index in sharding.addressable_devices_indices_map((batch_size,)).values()
    )
    lo, hi = spans[0][0], spans[0][1]
    for a, b in spans[1:]:
        if a > hi:
            raise ConfigError(f"devices: this process's devices hold rows {spans} of the batch, not one block")
        hi = max(hi, b)
    return lo, hi


def _on_process_0(fn: Callable[[], bool], what: str) -> bool:
    """``fn()`` run by process 0 alone, its (boolean) answer given to every process; an error
    there is raised there and, as a ConfigError naming ``what``, in the others."""
    if jax.process_count() == 1:
        return fn()
    from jax.experimental import multihost_utils

    answer, error = 0, None
    if jax.process_index() == 0:
        try:
            answer = int(bool(fn()))
        except Exception as e:  # raised below, after the others heard of it
            answer, error = -1, e
    answer = int(multihost_utils.broadcast_one_to_all(np.int32(answer)))
    if error is not None:
        raise error
    if answer < 0:
        raise ConfigError(f"{what}: process 0 refused it (its error says why)")
    return bool(answer)


def _local(x: Any) -> np.ndarray:
    """This process's copy of a replicated array (every process holds all of it)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        x = x.addressable_data(0)
    return np.asarray(x)


def _host_metrics(metrics: dict[str, jax.Array]) -> dict[str, Any]:
    out = {}
    for k, v in metrics.items():
        v = _local(v)
        out[k] = float(v) if v.ndim == 0 else [float(x) for x in v.ravel()]
    return out


def _summed_over_processes(counts: dict[str, int]) -> dict[str, int]:
    """Per-process counts summed over all processes (every process must call this)."""
    if jax.process_count() == 1:
        return counts
    from jax.experimental import multihost_utils

    keys = sorted(counts)
    gathered = multihost_utils.process_allgather(np.array([counts[k] for k in keys], np.int64))
    return dict(zip(keys, (int(x) for x in np.asarray(gathered).reshape(-1, len(keys)).sum(0))))


CURVE_KEYS = ("mu_pos", "global_auc", "local_auc")
CURVE_TRAIN_PAIRS = 4  # records of the training source (drawn with the evaluation seed)
CURVE_VALIDATION_PAIRS = 12  # records of each --validation domain (drawn with the evaluation seed)


class LearningCurve:
    """Held-out scores of the current network every ``config.eval_every`` steps: the protocol's
    held-out sets, plus pairs of the training source that training itself never draws (the
    evaluation seed), so that under- and over-fitting show."""

    def __init__(self, config: TrainConfig, source: Any) -> None:
        self.config = config
        self.sets = {
            **protocol.heldout_sets(config.eval_points),
            "train": protocol.source_set(source, CURVE_TRAIN_PAIRS),
            **{f"val_{name}": protocol.source_set(s, CURVE_VALIDATION_PAIRS)
               for name, s in validation_sources(config).items()},
        }

    def due(self, step: int) -> bool:
        return step % self.config.eval_every == 0

    def __call__(self, state) -> dict[str, dict[str, float]]:
        variables = jax.tree.map(_local, state["variables"])
        model = models.Model.from_variables(variables, group_sizes=self.config.group_sizes,
                                            l2_normalize=self.config.l2_normalize)
        stats = protocol.score(model.dense, self.sets, n_negatives=self.config.negatives)
        return {name: {k: float(s[k]) for k in CURVE_KEYS} for name, s in stats.items()}


class Progress:
    """A one-line progress bar on a terminal, plain lines every ``log_every`` steps otherwise."""

    def __init__(self, total: int, start: int, stream=sys.stderr):
        self.total, self.start, self.stream = total, start, stream
        self.t0 = time.perf_counter()
        self.tty = stream.isatty()

    def update(self, step: int, m: dict[str, Any], force_line: bool) -> None:
        done = step - self.start
        elapsed = time.perf_counter() - self.t0
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - step) / rate if rate > 0 else math.inf
        width = 24
        filled = int(width * step / self.total)
        neg = "/".join(f"{x:.3f}" for x in m["negative_distance"])
        text = (
            f"[{'#' * filled}{'.' * (width - filled)}] {step}/{self.total} "
            f"loss {m['loss']:.4f} pos {m['positive_distance']:.3f} neg {neg} "
            f"{rate:.2f} steps/s ETA {fmt_time(eta)}"
        )
        if self.tty:
            self.stream.write("\r" + text + ("\n" if force_line and step == self.total else ""))
        elif force_line:
            self.stream.write(text + "\n")
        self.stream.flush()


def train_and_evaluate(
    config: TrainConfig,
    workdir: str | os.PathLike | None = None,
    *,
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
    stop_after: int | None = None,
    source: Any = None,
    data_cache: str | None = None,
) -> dict[str, Any]:
    """Trains (or resumes) a run and closes with a short held-out evaluation.

    The stages, each its own function: :func:`_check_before_writing` (everything that can be
    refused, before the first write), the workdir, :func:`_start_state` (restored or new),
    :func:`_train_steps` (the loop: batches, steps, metrics, checkpoints) and
    :func:`_final_evaluation`.

    Args:
      config: a resolved config (:func:`train.config.resolve`).
      workdir: the run directory (default ``runs/<preset>-<time>``).
      log: where progress messages go.
      stop_after: stop (with a checkpoint) after this global step, as if interrupted; for
        testing exact resume.
      source: a ``PairSource`` to train on instead of the one ``config.data`` names.
      data_cache: a folder keeping the named source's records for reuse (``--data-cache``).

    Returns:
      ``{'workdir', 'step', 'metrics' (last logged), 'evaluation' (or None)}``; the evaluation
      holds the held-out scores per set and, under ``'initial'``, those of the run's step-0
      network.
    """
    initialize_distributed(config)
    primary = jax.process_index() == 0
    if not primary:
        user_log, index = log, jax.process_index()
        log = lambda s: user_log(f"[process {index}] {s}")  # noqa: E731
    workdir = Path(workdir) if workdir is not None else default_workdir(config)
    source, n_devices, curve = _check_before_writing(config, workdir, source, data_cache, primary=primary)
    resumed = _on_process_0(lambda: prepare_workdir(config, workdir), "workdir")
    mesh = step_lib.make_mesh(n_devices)
    train_step = step_lib.jitted_train_step(config, mesh)
    init_key, start, state, data_state, step_key = _start_state(
        config, workdir, step_lib.state_sharding(mesh), resumed=resumed, log=log, primary=primary)
    mngr = ckpt.manager(workdir, keep=config.keep_checkpoints)
    metrics_log = _MetricsLog(workdir, tensorboard=config.tensorboard and primary, enabled=primary)
    if curve is not None and start == 0:
        metrics_log.write({"step": 0, "heldout": curve(state)})
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    log(
        f"training {config.preset} ({config.n_dims}D, strategies {','.join(config.strategies)}) "
        f"on '{config.data}' for steps {start}..{config.steps} on {n_devices} device(s)"
        + (f" of {jax.process_count()} processes" if jax.process_count() > 1 else "")
        + (f", {config.data_workers} data worker(s)" if config.data_workers else "")
        + f"; run: {workdir}"
    )
    last: dict[str, Any] = {}
    try:
        if start < end:
            state, last = _train_steps(
                config, workdir, source, train_step, state, step_key, step_lib.batch_sharding(mesh),
                start=start, end=end, data_state=data_state, mngr=mngr, metrics_log=metrics_log,
                curve=curve, log=log, primary=primary)
    finally:
        metrics_log.close()
    mngr.close()
    final_step = int(_local(state["step"]))
    log(f"saved step {final_step} to {workdir / ckpt.CHECKPOINT_SUBDIR}")
    evaluation = None
    if final_step >= config.steps and config.eval_points > 0 and primary:
        evaluation = _final_evaluation(config, workdir, state, init_key, log)
    log(f"run directory: {workdir}")
    return {"workdir": str(workdir), "step": final_step, "metrics": last, "evaluation": evaluation}


def _check_before_writing(config: TrainConfig, workdir: Path, source: Any, data_cache: str | None, *,
                          primary: bool) -> tuple[Any, int, LearningCurve | None]:
    """Everything that can be refused, before the first write: the workdir, the optional
    packages, the source (built from ``config.data`` unless given), the devices and the
    ``--init-from`` network. Returns ``(source, devices, learning curve or None)``; the curve's
    held-out and training-source pairs are drawn here too."""
    check_workdir(workdir)
    require_optional_dependencies(config)
    if source is None:
        source = build_training_source(config, cache=data_cache)  # validates data paths and options
    check_source(source, config)
    n_devices = choose_devices(config)
    curve = LearningCurve(config, source) if primary and config.eval_every and config.eval_points else None
    if config.init_from:  # a network that cannot be read is refused before any write
        step_lib.start_from_model(config.init_from, config.n_dims)
    return source, n_devices, curve


def _start_state(config: TrainConfig, workdir: Path, replicated, *, resumed: bool, log: Callable[[str], None],
                 primary: bool) -> tuple[jax.Array, int, Any, dict[str, Any] | None, jax.Array]:
    """``(init key, start step, state, data pipeline state or None, step key)``: the newest
    intact checkpoint of a resumed run (its metrics trimmed to it), else the initial state;
    state and step key replicated on the mesh."""
    init_key, step_key = step_lib.seed_keys(config)
    make_state = lambda: step_lib.initial_state(config, init_key)  # noqa: E731
    start, state, data_state = 0, None, None
    if resumed:
        abstract = jax.eval_shape(make_state)
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=replicated), abstract
        )
        start, state, data_state = restore_run(workdir, abstract, log, move_damaged=primary)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.assert_equal(start, f"the processes restored different steps of {workdir}")
        if state is not None:
            log(f"resumed {workdir} from step {start}")
        if primary:
            trim_metrics(workdir / METRICS_FILE, start)
    if jax.process_count() == 1:
        if state is None:
            state = jax.device_put(make_state(), replicated)
        step_key = jax.device_put(step_key, replicated)
    else:  # device_put cannot reach other processes' devices: every process builds its copy
        if state is None:
            state = jax.jit(make_state, out_shardings=replicated)()
        step_key = jax.jit(lambda: step_lib.seed_keys(config)[1], out_shardings=replicated)()
    return init_key, start, state, data_state, step_key


class _MetricsLog:
    """``metrics.jsonl`` (and TensorBoard, where asked) of process 0; the other processes write
    nothing."""

    def __init__(self, workdir: Path, *, tensorboard: bool, enabled: bool):
        self.path = workdir / METRICS_FILE
        self.enabled = enabled
        self.writer = _tensorboard_writer(workdir) if tensorboard else None

    def write(self, line: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        if self.writer is not None:
            _tensorboard_log(self.writer, line["step"], line)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _train_steps(config: TrainConfig, workdir: Path, source: Any, train_step, state, step_key, batch_sharding, *,
                 start: int, end: int, data_state: dict[str, Any] | None, mngr, metrics_log: _MetricsLog,
                 curve: LearningCurve | None, log: Callable[[str], None], primary: bool) -> tuple[Any, dict[str, Any]]:
    """Steps ``start .. end - 1``: each batch from the pipeline (this process's rows), the
    step, a refusal on a non-finite loss (nothing of it saved), the metrics every
    ``log_every`` steps (with the learning curve every ``eval_every``), a checkpoint every
    ``checkpoint_every`` steps and at ``end``. Returns ``(state, last logged metrics)``."""
    checkpoint_config = ckpt.checkpoint_config(config.to_json(), state["variables"])
    try:
        loader = Pipeline(
            source, seed=config.seed, batch_size=config.batch_size, start_step=start,
            stop=end, end=config.steps, rows=process_rows(batch_sharding, config.batch_size),
            workers=config.data_workers, min_positives=config.min_positives, state=data_state,
        )
    except ValueError as e:  # a saved iterator state of another pipeline layout
        raise ckpt.CheckpointError(f"workdir: step {start} of {workdir}: {e}") from None
    last: dict[str, Any] = {}
    progress = Progress(config.steps, start)
    window_t0, window_steps = time.perf_counter(), 0
    skipped = {"skipped_corrupt": 0, "skipped_few_positives": 0}
    data_time = {"data_seconds": 0.0, "wait_seconds": 0.0}
    global_shape = lambda a: (config.batch_size, *a.shape[1:])  # noqa: E731
    try:
        for step, batch, stats in loader:
            for k in skipped:
                skipped[k] += int(stats.get(k, 0))
            for k in data_time:
                data_time[k] += float(stats.get(k, 0.0))
            for message in stats.get("errors", ()):
                log(f"step {step}: skipped a pair: {message}")
            arrays = {
                k: jax.make_array_from_process_local_data(
                    batch_sharding, np.asarray(batch[k]), global_shape(batch[k]))
                for k in ("image1", "image2", "matches", "valid")
            }
            new_state, metrics = train_step(state, arrays, step_key)
            host = _host_metrics(metrics)
            if not math.isfinite(host["loss"]):
                latest = mngr.latest_step()
                kept = (f"the last good checkpoint is step {latest} in {workdir}" if latest is not None
                        else f"no checkpoint of {workdir} was saved yet")
                raise TrainingError(
                    f"non-finite loss ({host['loss']}) at step {step}; stopped without saving "
                    f"it; {kept}"
                )
            state = new_state
            done = step + 1
            window_steps += 1
            is_log = done % config.log_every == 0 or done == end
            if config.eval_every and config.eval_points and done % config.eval_every == 0:
                if curve is not None:
                    host["heldout"] = curve(state)
                is_log = True
            if is_log:
                now = time.perf_counter()
                host["steps_per_second"] = window_steps / max(now - window_t0, 1e-9)
                # Per-step data preparation (in the background thread or the workers) and
                # the time the step actually waited for it, averaged over the logging
                # window (process 0's: each process prepares its own rows).
                host.update({k: v / window_steps for k, v in data_time.items()})
                host.update(_summed_over_processes(skipped))  # totals since the processes started
                host["available_positives"] = float(np.mean(batch["num_available"]))
                host["step"] = done
                window_t0, window_steps = now, 0
                data_time = dict.fromkeys(data_time, 0.0)
                metrics_log.write(host)
                last = host
            if primary:
                progress.update(done, host, force_line=is_log)
            if (done % config.checkpoint_every == 0 or done == end) and done not in mngr.all_steps():
                ckpt.write_step(mngr, done, state, checkpoint_config, loader.get_state())
    finally:
        loader.close()
    return state, last


def _final_evaluation(config: TrainConfig, workdir: Path, state, init_key: jax.Array,
                      log: Callable[[str], None]) -> dict[str, Any]:
    """The held-out scores of the trained network and, under ``'initial'``, of the run's step-0
    network (the baseline a recipe has to beat: its random initialisation, which already
    separates matches well, or the network ``--init-from`` names); written to
    ``evaluation.json``."""
    variables = jax.tree.map(_local, state["variables"])
    evaluation = heldout.evaluate_heldout(variables, config, log=log)
    start = f"--init-from {config.init_from}" if config.init_from else "random"
    log(f"the initial network of this run ({start}):")
    evaluation["initial"] = heldout.evaluate_heldout(
        jax.device_get(step_lib.initial_variables(config, init_key)), config, log=log
    )
    (workdir / "evaluation.json").write_text(json.dumps(evaluation, indent=2))
    return evaluation


def _tensorboard_writer(workdir: Path):
    from tensorboardX import SummaryWriter  # importable: require_optional_dependencies

    return SummaryWriter(str(workdir / "tensorboard"))


def _tensorboard_log(writer, step: int, metrics: dict[str, Any], prefix: str = "") -> None:
    for k, v in metrics.items():
        k = prefix + k
        if isinstance(v, dict):
            _tensorboard_log(writer, step, v, prefix=k + "/")
        elif isinstance(v, list):
            for i, x in enumerate(v):
                writer.add_scalar(f"{k}/{i}", x, step)
        elif isinstance(v, (int, float)):
            writer.add_scalar(k, v, step)
