"""``python -m train.posenet [--features MODEL] [--finetune] [--beta B] [--data-root DIR] [--workdir DIR] ...``

Trains PoseNet (paper section 5.3; Kendall et al. 2015) on one scene: a ResNet regressor
(:class:`sand_jax.heads.posenet.PoseNet`; ``--blocks 3,4,6,3 --width 64`` is the paper's
ResNet34, the default a small one for CPU runs) of camera position and orientation from the
SAND features of an image, or from the image itself (``--features none``, PoseNet's baseline),
with PoseNet's loss ``||x - x_hat|| + beta ||q - q_hat / |q_hat| ||`` (sign-invariant in q) and
a constant learning rate, as the paper. ``--features`` is a ``train.main`` run, a published
PyTorch checkpoint, or ``random:N`` (a random N-channel SAND network seeded by ``--seed``).
Frozen features are computed once for the whole training split (inference-mode batch norm);
``--finetune`` trains the SAND branch too from step ``--finetune-after`` at
``--feature-lr-scale`` times the learning rate (its batch norm keeps its running statistics).
After the last step the regressor's batch-norm statistics are recomputed over the training split
with the final features (``--recompute-bn``, default true; see :func:`recompute_head_stats`).

Data: ``--data-root DIR``, a Cambridge Landmarks scene folder (:mod:`sand_jax.data.cambridge`),
or by default the rendered scene of ``--scene-seed`` (written once in that layout under
``runs/posenet-scenes/``). Every image is resized to ``--image-hw``. Positions are regressed as
offsets from the training split's mean position and orientations from its mean orientation
(both stored with the run), so a zero output is already a pose inside the scene.

The batch of step ``s`` is ``batch_size`` training images drawn without replacement by
``default_rng([seed, s])``: a resumed run (the same command and ``--workdir``) continues
exactly. The run closes with the median position (m) and rotation (deg) errors on the test split
(``RUN/evaluation.json``); ``python -m eval.posenet`` compares runs.

Exit codes: 0 done, 2 bad settings (nothing written), 3 the run stopped on a non-finite loss.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sand_jax.data.record import DataError
from train import rundir
from train.rundir import METRICS_FILE, TrainingError
from train.posenet_config import ConfigError, PoseNetConfig, parse_args, random_dims

SCENES_DIR = Path("runs") / "posenet-scenes"
FEATURE_CHUNK = 8  # images per forward pass when computing frozen features


# ----------------------------------------------------------------------------------- data


def scene_folder(config: PoseNetConfig) -> Path:
    """Where the rendered scene of ``config`` lives (``--data-root`` when given)."""
    if config.data_root:
        return Path(config.data_root)
    h, w = config.image_hw
    return SCENES_DIR / f"seed{config.scene_seed}-{h}x{w}-{config.n_train}-{config.n_test}"


def load_data(config: PoseNetConfig, log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """``{'train', 'test'}`` :class:`sand_jax.data.cambridge.PoseSplit` of the run's scene.
    The rendered default is written once (into a temporary folder renamed into place, so two
    runs starting together never read half a scene) and then read like any scene folder."""
    from sand_jax.data import cambridge

    root = scene_folder(config)
    if config.data_root:
        if not root.is_dir():
            raise DataError(f"data-root: {root} is not a folder (a Cambridge Landmarks scene folder)")
    elif not (root / "dataset_test.txt").is_file():
        log(f"rendering the PoseNet scene {root} ({config.n_train} + {config.n_test} views, once)")
        splits = cambridge.render_scene(config.scene_seed, image_hw=config.image_hw, n_train=config.n_train,
                                        n_test=config.n_test)
        tmp = root.with_name(root.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        cambridge.write_scene(tmp, splits)
        try:
            os.replace(tmp, root)
        except OSError:  # another run put it there first: the same seed renders the same scene
            shutil.rmtree(tmp, ignore_errors=True)
    return {s: cambridge.read_split(root, s, image_hw=config.image_hw) for s in ("train", "test")}


def reference_pose(positions: np.ndarray, quaternions: np.ndarray) -> dict[str, np.ndarray]:
    """The scene's reference pose: the mean position ``(3,)`` and the normalised mean of the
    quaternions ``(4,)`` after flipping each into the first one's hemisphere (q and -q are one
    rotation; a plain mean of mixed signs could cancel)."""
    q = np.where((quaternions @ quaternions[0] < 0)[:, None], -quaternions, quaternions).mean(0)
    return {"position": positions.mean(0).astype(np.float32), "quaternion": (q / np.linalg.norm(q)).astype(np.float32)}


def batch_indices(config: PoseNetConfig, step: int, n: int) -> np.ndarray:
    """The training images of ``step``: ``batch_size`` of ``n``, without replacement."""
    return np.random.default_rng([config.seed, step]).choice(n, config.batch_size, replace=False)


# ------------------------------------------------------------------------------- features


def load_features(config: PoseNetConfig, key) -> tuple[dict | None, tuple[int, ...], bool, str]:
    """``(variables, group_sizes, l2_normalize, description)`` of the SAND branch (None for
    ``--features none``)."""
    import sand_jax
    from sand_jax import checkpoint, protocol

    if config.raw:
        return None, (), False, "raw images"
    n = random_dims(config.features)
    if n is not None:
        return sand_jax.init(key, n), (n,), False, f"random {n}D SAND network"
    path = Path(config.features)
    if not path.exists():
        raise ConfigError(f"features: no such run directory or checkpoint, nor random:N or none (got {config.features!r})")
    if path.is_file():
        variables = checkpoint.load_torch(path)
        n = sand_jax.n_dims_of(variables)
        return variables, (n,), False, f"published checkpoint {path}"
    variables, stored = checkpoint.load(path)
    n = sand_jax.n_dims_of(variables)
    sizes, names = protocol.channel_groups(stored, n)
    return variables, sizes, bool(stored.get("l2_normalize")), f"run {path} step {stored['step']} ({'+'.join(names) or n})"


@functools.lru_cache(maxsize=4)
def _dense_fn(group_sizes: tuple[int, ...], l2: bool, compiler_options: tuple[tuple[str, Any], ...]):
    import jax

    import sand_jax

    def dense(variables, images):
        d = sand_jax.features(variables, images)
        return sand_jax.normalize_groups(d, group_sizes) if l2 else d

    return jax.jit(dense, compiler_options=dict(compiler_options) or None)


def inputs_of(variables: dict | None, images: np.ndarray, group_sizes: tuple[int, ...], l2: bool,
              compiler_options: tuple[tuple[str, Any], ...] = ()) -> np.ndarray:
    """The regressor's inputs for uint8 ``images (N, H, W, 3)``: float32 ``(N, H, W, C)``, the
    SAND features (inference mode) or, without a SAND branch, the images in [0, 1]."""
    x = images.astype(np.float32) / 255.0
    if variables is None:
        return x
    dense = _dense_fn(tuple(group_sizes), bool(l2), tuple(compiler_options))
    out, chunk = [], min(FEATURE_CHUNK, len(x))
    for i in range(0, len(x), chunk):
        part = x[i:i + chunk]
        pad = chunk - len(part)  # one compiled shape for every chunk
        full = np.concatenate([part, np.repeat(part[-1:], pad, 0)]) if pad else part
        out.append(np.asarray(dense(variables, full))[:len(part)])
    return np.concatenate(out)


# ------------------------------------------------------------------------------ the steps


def step_key(config: PoseNetConfig) -> PoseNetConfig:
    """``config`` with every field the steps do not depend on at its default (all but the model
    and optim sections and the image size): equal keys, equal compiled steps."""
    keep = {"image_hw"} | set(config.section("model")) | set(config.section("optim"))
    drop = {"steps", "finetune_after", "recompute_bn"}  # bookkeeping of the loop, not of one step
    return dataclasses.replace(config, **{f.name: f.default for f in dataclasses.fields(config)
                                          if f.name not in keep or f.name in drop})


def make_steps(config: PoseNetConfig, n_channels: int, group_sizes: tuple[int, ...] = (), l2_normalize: bool = False,
               compiler_options: tuple[tuple[str, Any], ...] = ()):
    """``(init_state, frozen_step, finetune_step)``. ``init_state(key, sand_variables,
    reference)``; both steps are ``(state, batch) -> (state, metrics)``, jitted with the state
    donated. The frozen step trains the regressor on precomputed ``batch['inputs']``; the
    fine-tuning step runs the SAND branch on ``batch['images']`` (uint8) and updates it with its
    own Adam. Cached: configs that differ only in data or bookkeeping share compiled steps."""
    return _make_steps(step_key(config), int(n_channels), tuple(group_sizes), bool(l2_normalize), tuple(compiler_options))


@functools.lru_cache(maxsize=4)
def _make_steps(config: PoseNetConfig, n_channels: int, group_sizes: tuple[int, ...], l2_normalize: bool,
                compiler_options: tuple[tuple[str, Any], ...]):
    import jax
    import jax.numpy as jnp
    import optax

    import sand_jax
    from sand_jax.heads import posenet

    net = posenet.PoseNet(config.blocks, config.width)
    tx_head = optax.adam(config.learning_rate)
    tx_sand = optax.adam(config.learning_rate * config.feature_lr_scale)
    h, w = config.image_hw

    # Run once per process: XLA's cheap backend passes compile the random draws in a fraction of
    # the time (their values are integer hashing and one scaling, the same either way).
    @functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0,
                                                  "xla_llvm_disable_expensive_passes": True})
    def _init_head(key):
        return net.init(key, jnp.zeros((1, h, w, n_channels), jnp.float32), train=False)

    def init_state(key, sand_variables, reference):
        head = _init_head(key)
        state = {"step": jnp.zeros((), jnp.int32), "head": {"params": head["params"], "batch_stats": head["batch_stats"]},
                 "opt_head": tx_head.init(head["params"]),
                 "reference": {k: jnp.asarray(v, jnp.float32) for k, v in reference.items()}}
        if sand_variables is not None:
            state["variables"] = sand_variables
        if config.finetune:
            state["opt_sand"] = tx_sand.init(sand_variables["params"])
        return state

    def head_loss(head_params, head_stats, inputs, batch, reference):
        out, updates = net.apply({"params": head_params, "batch_stats": head_stats}, inputs, train=True,
                                 mutable=["batch_stats"])
        x_hat, q_hat = posenet.split_output(out, reference["position"], reference["quaternion"])
        loss, terms = posenet.pose_loss(x_hat, q_hat, batch["position"], batch["quaternion"], beta=config.beta)
        return loss, (terms, updates["batch_stats"])

    def frozen_step(state, batch):
        head = state["head"]
        (loss, (terms, stats)), g = jax.value_and_grad(head_loss, has_aux=True)(
            head["params"], head["batch_stats"], batch["inputs"], batch, state["reference"])
        updates, opt_head = tx_head.update(g, state["opt_head"], head["params"])
        new = {**state, "step": state["step"] + 1, "opt_head": opt_head,
               "head": {"params": optax.apply_updates(head["params"], updates), "batch_stats": stats}}
        return new, {**terms, "loss": loss, "grad_norm": optax.tree.norm(g)}

    def finetune_step(state, batch):
        head, sand = state["head"], state["variables"]
        images = batch["images"].astype(jnp.float32) / 255.0

        def full_loss(head_params, sand_params):
            dense = sand_jax.features({"params": sand_params, "batch_stats": sand["batch_stats"]}, images)
            if l2_normalize:
                dense = sand_jax.normalize_groups(dense, group_sizes)
            return head_loss(head_params, head["batch_stats"], dense, batch, state["reference"])

        (loss, (terms, stats)), (g_head, g_sand) = jax.value_and_grad(full_loss, argnums=(0, 1), has_aux=True)(
            head["params"], sand["params"])
        up_head, opt_head = tx_head.update(g_head, state["opt_head"], head["params"])
        up_sand, opt_sand = tx_sand.update(g_sand, state["opt_sand"], sand["params"])
        new = {**state, "step": state["step"] + 1, "opt_head": opt_head, "opt_sand": opt_sand,
               "head": {"params": optax.apply_updates(head["params"], up_head), "batch_stats": stats},
               "variables": {"params": optax.apply_updates(sand["params"], up_sand), "batch_stats": sand["batch_stats"]}}
        return new, {**terms, "loss": loss, "grad_norm": optax.tree.norm((g_head, g_sand))}

    options = dict(compiler_options) or None
    return (init_state, jax.jit(frozen_step, donate_argnums=0, compiler_options=options),
            jax.jit(finetune_step, donate_argnums=0, compiler_options=options))


def bn_order(config: PoseNetConfig, n: int) -> np.ndarray:
    """The order of the training images in which :func:`recompute_head_stats` batches them (a
    stream of its own: ``[seed, steps, 1]`` is no step's batch)."""
    return np.random.default_rng([config.seed, config.steps, 1]).permutation(n)


def recompute_head_stats(state: dict, config: PoseNetConfig, train, inputs: np.ndarray | None, group_sizes, l2: bool,
                         compiler_options: tuple[tuple[str, Any], ...] = ()) -> tuple[dict, float]:
    """``state`` with the regressor's batch-norm statistics replaced by those of the whole
    training split (:func:`sand_jax.heads.posenet.recompute_batch_stats`, in batches of
    ``batch_size``), its inputs being the features of the state's own SAND branch (``inputs``
    when given: the frozen features). Also returns the mean relative difference between the
    running averages it replaces and the recomputed statistics.

    Why: a fine-tuned SAND branch moves its features every step (8 steps at 1e-4 moved the
    default run's by 23 %), while the running averages (momentum 0.9) are a mean over the features
    of the last ~10 steps: evaluated with them, the regressor's inputs are normalised off-centre
    (README, PoseNet: 0.49 m with the running averages, 0.37 m with recomputed statistics)."""
    import jax

    from sand_jax.heads import posenet

    if inputs is None:
        inputs = inputs_of(state.get("variables"), train.images, group_sizes, l2, compiler_options)
    head = posenet.recompute_batch_stats(state["head"], inputs, blocks=config.blocks, width=config.width,
                                         batch_size=config.batch_size, order=bn_order(config, len(inputs)))
    gaps = []
    for old, new in zip(jax.tree.leaves(state["head"]["batch_stats"]), jax.tree.leaves(head["batch_stats"])):
        old, new = np.asarray(old, np.float64), np.asarray(new, np.float64)
        gaps.append(float(np.linalg.norm(old - new) / max(np.linalg.norm(new), 1e-12)))
    return {**state, "head": head}, float(np.mean(gaps))


# ------------------------------------------------------------------------------ run folder


def default_workdir(config: PoseNetConfig) -> Path:
    name = "raw" if config.raw else ("random" + config.features[7:] if config.features.startswith("random:")
                                     else Path(config.features).name)
    return Path("runs") / f"posenet-{name}{'-ft' if config.finetune else ''}-{time.strftime('%Y%m%d-%H%M%S')}"


def prepare_workdir(config, workdir: Path) -> bool:
    """:func:`train.rundir.prepare_workdir` for this trainer's config."""
    return rundir.prepare_workdir(config, workdir, what="a train.posenet config")


def stored_config(config: PoseNetConfig, variables: dict | None, group_sizes, l2: bool, scene: str) -> dict[str, Any]:
    """What every checkpoint carries: the flags, the SAND groups, the scene folder (``""``: data
    given in memory), ``kind: posenet`` (what :func:`sand_jax.heads.posenet.load_run` checks)
    and the checkpoint format version."""
    from sand_jax import checkpoint as ckpt

    extra = {**config.to_json(), "kind": "posenet", "group_sizes": list(group_sizes), "l2_normalize": l2,
             "scene": scene}
    if variables is None:
        return {**extra, "format_version": ckpt.FORMAT_VERSION, "n_dims": 0}
    return ckpt.checkpoint_config(extra, variables)


def _fmt_time(seconds: float) -> str:
    return "--:--" if not math.isfinite(seconds) else f"{int(seconds) // 60:d}:{int(seconds) % 60:02d}"


# ------------------------------------------------------------------------------ the loop


def train_and_evaluate(
    config: PoseNetConfig,
    workdir: str | os.PathLike | None = None,
    *,
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
    stop_after: int | None = None,
    data: dict[str, Any] | None = None,
    compiler_options: tuple[tuple[str, Any], ...] = (),
) -> dict[str, Any]:
    """Trains (or resumes) a run, then scores it on the test split.

    Args:
      config: a validated config.
      workdir: the run directory (default ``runs/posenet-<features>-<time>``).
      log: where progress goes.
      stop_after: stop (with a checkpoint) after this global step, as if interrupted (tests).
      data: ``{'train', 'test'}`` :class:`sand_jax.data.cambridge.PoseSplit` to use instead of
        the scene ``config`` names (tests).
      compiler_options: XLA options for the compiled steps (tests use cheaper backend passes).

    Returns:
      ``{'workdir', 'step', 'metrics' (last logged), 'evaluation' (or None when stopped early)}``.
    """
    import jax

    from sand_jax import checkpoint as ckpt

    workdir = Path(workdir) if workdir is not None else default_workdir(config)
    init_key, head_key = jax.random.split(jax.random.key(config.seed))
    sand_variables, group_sizes, l2, described = load_features(config, init_key)  # ConfigError before writing
    scene = ""
    if data is None:
        data, scene = load_data(config, log), str(scene_folder(config).absolute())  # DataError before the run directory is written
    train = data["train"]
    if len(train.names) < config.batch_size:
        raise ConfigError(f"batch-size: the training split has {len(train.names)} images, fewer than the batch")
    resumed = prepare_workdir(config, workdir)
    positions, quaternions = train.positions.astype(np.float32), train.quaternions.astype(np.float32)
    n_channels = sum(group_sizes) if sand_variables is not None else 3
    init_state, frozen_step, finetune_step = make_steps(config, n_channels, group_sizes, l2, compiler_options)
    reference = reference_pose(train.positions, train.quaternions)
    # Committed to the device, as a restored state is: both then hit one compiled step.
    state = jax.device_put(init_state(head_key, sand_variables, reference), jax.devices()[0])
    mngr = ckpt.manager(workdir, keep=config.keep_checkpoints)
    start = 0
    if resumed and mngr.latest_step() is not None:
        start = int(mngr.latest_step())
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding,
                                                               weak_type=a.weak_type), state)
        state = ckpt.read_step(mngr, start, abstract)
        log(f"resumed {workdir} from step {start}")
    inputs, t_features = None, time.perf_counter()
    if not config.finetune or start < config.finetune_after:
        # Frozen steps remain: the features of the run's starting SAND branch, computed once.
        inputs = inputs_of(sand_variables, train.images, group_sizes, l2, compiler_options)
    t_features = time.perf_counter() - t_features
    meta = stored_config(config, sand_variables, group_sizes, l2, scene)
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    phase_of = lambda s: "finetune" if config.finetune and s >= config.finetune_after else "frozen"  # noqa: E731
    log(f"training PoseNet (blocks {','.join(map(str, config.blocks))}, width {config.width}) on {described}, "
        f"{len(train.names)} training images {config.image_hw[0]}x{config.image_hw[1]}, beta {config.beta}, "
        f"steps {start}..{config.steps}" + (f" (SAND fine-tuned from {config.finetune_after})" if config.finetune else "")
        + f"; run: {workdir}")
    last: dict[str, Any] = {}
    bn_gap = None
    t_train = time.perf_counter()
    try:
        t0, window_t0, window = time.perf_counter(), time.perf_counter(), 0
        for step in range(start, end):
            idx = batch_indices(config, step, len(train.names))
            batch = {"position": positions[idx], "quaternion": quaternions[idx]}
            if phase_of(step) == "frozen":
                new_state, metrics = frozen_step(state, {**batch, "inputs": inputs[idx]})
            else:
                new_state, metrics = finetune_step(state, {**batch, "images": train.images[idx]})
            host = {k: float(v) for k, v in jax.device_get(metrics).items()}
            if not math.isfinite(host["loss"]):
                raise TrainingError(f"non-finite loss ({host['loss']}) at step {step}; stopped without saving it. "
                                    f"The last good checkpoint is step {mngr.latest_step()} in {workdir}")
            state, done = new_state, step + 1
            window += 1
            if done % config.log_every == 0 or done == end:
                now = time.perf_counter()
                host.update(step=done, steps_per_second=window / max(now - window_t0, 1e-9), phase=phase_of(step))
                window_t0, window = now, 0
                with (workdir / METRICS_FILE).open("a") as f:
                    f.write(json.dumps(host) + "\n")
                rate = (done - start) / max(now - t0, 1e-9)
                log(f"[{done}/{config.steps}] {host['phase']} loss {host['loss']:.3f} position {host['position']:.3f} "
                    f"orientation {host['orientation']:.4f} {rate:.2f} steps/s "
                    f"ETA {_fmt_time((config.steps - done) / rate if rate > 0 else math.inf)}")
                last = host
            if done == config.steps and config.recompute_bn:
                # Part of the last step: the stored final state carries the recomputed statistics.
                state, bn_gap = recompute_head_stats(state, config, train, None if phase_of(step) == "finetune" else inputs,
                                                     group_sizes, l2, compiler_options)
                log(f"recomputed the regressor's batch-norm statistics over the training split "
                    f"(the running averages differed by {100 * bn_gap:.1f} % on average)")
            if (done % config.checkpoint_every == 0 or done == end) and done not in mngr.all_steps():
                ckpt.write_step(mngr, done, state, meta)
    finally:
        mngr.close()
    t_train = time.perf_counter() - t_train
    final_step = int(jax.device_get(state["step"]))
    log(f"saved step {final_step} to {workdir / ckpt.CHECKPOINT_SUBDIR}")
    evaluation = None
    if final_step >= config.steps:
        host_state = jax.device_get(state)
        evaluation = evaluate(host_state, config, group_sizes, l2, data["test"], compiler_options)
        evaluation["seconds"] = {"features": t_features, "training": t_train}
        if bn_gap is not None:  # None on a resumed finished run: its stored state already has them
            evaluation["bn_recomputed_relative_change"] = bn_gap
        (workdir / "evaluation.json").write_text(json.dumps(evaluation, indent=2))
        log("test split: " + json.dumps(evaluation["summary"]))
    log(f"run directory: {workdir}")
    return {"workdir": str(workdir), "step": final_step, "metrics": last, "evaluation": evaluation}


def evaluate(state: dict, config: PoseNetConfig, group_sizes, l2: bool, test,
             compiler_options: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """Median (and mean) position (m) and rotation (deg) errors of ``state`` on ``test``."""
    from sand_jax.heads import posenet

    inputs = inputs_of(state.get("variables"), test.images, group_sizes, l2, compiler_options)
    x_hat, q_hat = posenet.predict(state["head"], state["reference"], inputs, blocks=config.blocks, width=config.width)
    dx = posenet.position_error(x_hat, test.positions)
    dq = posenet.rotation_error_deg(q_hat, test.quaternions)
    return {"summary": {"median_position_m": float(np.median(dx)), "median_rotation_deg": float(np.median(dq)),
                        "mean_position_m": float(np.mean(dx)), "mean_rotation_deg": float(np.mean(dq)),
                        "test_images": len(dx)}}


def main(argv: list[str] | None = None) -> int:
    return rundir.exit_status(lambda: train_and_evaluate(*parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
