"""The training state, the optimiser and the pure update step ``train_step(state, batch, key)``."""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import sand_jax
from sand_jax import losses, mining, models
from sand_jax.hard_negatives import hardest_negatives
from sand_jax.nn.network import DEFAULT_PADDING
from sand_jax.nn.precision import compiler_options
from train.config import ConfigError, TrainConfig

State = dict[str, Any]  # {'step': int32 scalar, 'variables': {...}, 'opt_state': ...}
Batch = dict[str, jax.Array]  # image1/image2 (B, H, W, 3), matches (B, N, 4), valid (B, N)

DATA_AXIS = "data"

# --precision -> the network's compute dtype. Master weights, optimiser state, batch-norm
# statistics, the weight gradients, the descriptors and the loss stay float32 either way
# (sand_jax.nn.precision); bfloat16's exponent range needs no loss scaling.
COMPUTE_DTYPES = {"fp32": jnp.float32, "bf16": jnp.bfloat16}


def network_dtype(config: TrainConfig):
    """The network's compute dtype of ``config.precision``."""
    return COMPUTE_DTYPES[config.precision]


def learning_rate_schedule(config: TrainConfig) -> optax.Schedule:
    """Linear warm-up, then constant or cosine decay to ``final_lr_fraction`` of the peak."""
    peak = config.learning_rate
    warmup = min(config.warmup_steps, config.steps - 1)
    if config.schedule == "constant":
        after = optax.constant_schedule(peak)
    else:
        after = optax.cosine_decay_schedule(
            peak, max(config.steps - warmup, 1), alpha=config.final_lr_fraction
        )
    if warmup <= 0:
        return after
    return optax.join_schedules(
        [optax.linear_schedule(peak / max(warmup, 1), peak, warmup), after], [warmup]
    )


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam (AdamW when weight decay is set) on the schedule, after global-norm clipping."""
    parts = []
    if config.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(config.grad_clip))
    schedule = learning_rate_schedule(config)
    if config.weight_decay > 0:
        parts.append(optax.adamw(schedule, weight_decay=config.weight_decay))
    else:
        parts.append(optax.adam(schedule))
    return optax.chain(*parts)


def seed_keys(config: TrainConfig) -> tuple[jax.Array, jax.Array]:
    """``(init_key, step_key)`` of a run, both from its seed (:func:`sand_jax.models.run_keys`)."""
    return models.run_keys(config.seed)


def initial_variables(config: TrainConfig, key: jax.Array | None = None) -> dict[str, Any]:
    """The network a run starts from (``key``: the run's init key by default): random, or the
    variables of the MODEL ``config.init_from`` names (:func:`sand_jax.models.initial_variables`)."""
    if config.init_from:
        variables = start_from_model(config.init_from, config.n_dims)
        return sand_jax.with_input_standardization(variables) if config.standardize_input else variables
    if key is None:
        key, _ = seed_keys(config)
    return models.initial_variables(key, config.n_dims, descriptor_init_scale=config.descriptor_init_scale,
                                    standardize_input=config.standardize_input)


def start_from_model(spec: str, n_dims: int) -> dict[str, Any]:
    """The variables of the MODEL ``spec`` (``--init-from``) as a run's step-0 network; its
    descriptor size must be the run's ``n_dims`` (a :class:`ConfigError` otherwise)."""
    try:
        model = models.load_model_spec(spec)
    except ValueError as e:  # ModelSpecError, CheckpointError, PretrainedError: one line each
        raise ConfigError(f"init-from: {e}") from None
    if model.n_dims != n_dims:
        raise ConfigError(f"init-from: {spec} has {model.n_dims} descriptor channels, the run {n_dims}")
    return jax.tree.map(lambda x: jnp.array(x, jnp.float32), model.variables)


def initial_state(config: TrainConfig, key: jax.Array) -> State:
    variables = initial_variables(config, key)
    return {
        "step": jnp.zeros((), jnp.int32),
        "variables": variables,
        "opt_state": make_optimizer(config).init(variables["params"]),
    }


def draw_negatives(config: TrainConfig, key: jax.Array, matches: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
    """The step's negative candidates for a batch: ``(B, S, N, K, 2)`` annulus samples around
    the image-2 points of ``matches (B, N, 4)``, one key per pair; ``K`` is
    ``config.hard_negatives`` when hard-negative mining is on (the loss then keeps the
    ``negatives`` hardest), else ``config.negatives``."""
    strategies = [(s.alpha, s.beta) for s in config.strategy_list]
    drawn = config.hard_negatives or config.negatives
    return jax.vmap(
        lambda k, pts: mining.mine(k, pts, tuple(image_hw), strategies, n=drawn)
    )(jax.random.split(key, matches.shape[0]), matches[..., 2:])


def pair_loss(
    config: TrainConfig, dense: jax.Array, batch: Batch, negatives: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The batch loss and its metrics from the dense maps ``(2B, H, W, C)`` of both images of
    every pair (image 1s first) and :func:`draw_negatives`' candidates."""
    b = batch["matches"].shape[0]
    group_sizes = config.group_sizes
    if config.l2_normalize:
        dense = sand_jax.normalize_groups(dense, group_sizes)
    if config.hard_negatives:
        negatives = jax.vmap(
            lambda f1, f2, m, c: hardest_negatives(f1, f2, m[:, :2], c, group_sizes=group_sizes, n=config.negatives)
        )(dense[:b], dense[b:], batch["matches"], negatives)
    loss, metrics = losses.batched_hierarchical_contrastive(
        dense[:b], dense[b:], batch["matches"], batch["valid"], negatives,
        margins=jnp.asarray(config.margins, jnp.float32), group_sizes=group_sizes,
    )
    if config.whole_image_weight > 0:
        whole, whole_metrics = losses.batched_whole_image_nce(
            dense[:b], dense[b:], batch["matches"], batch["valid"],
            annuli=[(s.alpha, s.beta) for s in config.strategy_list],
            temperatures=jnp.asarray(config.whole_image_temperatures, jnp.float32),
            stride=config.whole_image_stride, min_radius=config.whole_image_min_radius,
            group_sizes=group_sizes,
        )
        loss = loss + config.whole_image_weight * whole
        metrics = dict(metrics, **whole_metrics)
    if config.row_weight > 0:
        f1, f2, row_groups = dense[:b], dense[b:], tuple(group_sizes)
        if config.row_census_radius:  # the fused cost: the census as a fixed last group
            c1 = losses.census_transform(batch["image1"], radius=config.row_census_radius)
            c2 = losses.census_transform(batch["image2"], radius=config.row_census_radius)
            f1, f2 = jnp.concatenate([f1, c1], -1), jnp.concatenate([f2, c2], -1)
            row_groups += (c1.shape[-1],)
        row, row_metrics = losses.batched_row_disparity_nce(
            f1, f2, batch["matches"], batch["valid"], max_disparity=config.row_disparities,
            temperature=jnp.float32(config.row_temperature), group_sizes=row_groups,
        )
        loss = loss + config.row_weight * row
        metrics = dict(metrics, **row_metrics)
    if config.whole_image_weight > 0 or config.row_weight > 0:  # the paper's loss kept beside the total
        metrics = dict(metrics, contrastive_loss=metrics["loss"], loss=loss)
    return loss, metrics


def _step_fn(config: TrainConfig) -> Callable[[State, Batch, jax.Array], tuple[State, dict]]:
    tx = make_optimizer(config)
    schedule = learning_rate_schedule(config)

    def train_step(state: State, batch: Batch, key: jax.Array) -> tuple[State, dict]:
        step = state["step"]
        key = jax.random.fold_in(key, step)
        image1, image2 = batch["image1"], batch["image2"]
        negatives = draw_negatives(config, key, batch["matches"], image2.shape[1:3])
        params = state["variables"]["params"]
        batch_stats = state["variables"]["batch_stats"]

        def loss_fn(params):
            # Both images of every pair go through the branch as one batch, so the
            # batch-norm statistics are those of all images of the step.
            dense, new_stats = sand_jax.apply_train(
                {"params": params, "batch_stats": batch_stats},
                jnp.concatenate([image1, image2], axis=0),
                bn_momentum=config.bn_momentum,
                conv_impl=config.conv_impl,
                dtype=network_dtype(config),
            )
            loss, metrics = pair_loss(config, dense, batch, negatives)
            return loss, (metrics, new_stats)

        (loss, (metrics, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, state["opt_state"], params)
        new_state = {
            "step": step + 1,
            "variables": {"params": optax.apply_updates(params, updates), "batch_stats": new_stats},
            "opt_state": opt_state,
        }
        metrics = dict(metrics, grad_norm=optax.tree.norm(grads), learning_rate=schedule(step))
        return new_state, metrics

    return train_step


def make_mesh(n_devices: int) -> Mesh:
    """A 1-D ``data`` mesh over the first ``n_devices`` devices (all processes' devices)."""
    devices = jax.devices()[:n_devices]
    return Mesh(devices, (DATA_AXIS,))


def state_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())  # parameters and optimiser state replicated


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))  # pairs split over the data axis


def jitted_train_step(config: TrainConfig, mesh: Mesh):
    """The compiled ``train_step(state, batch, key) -> (state, metrics)`` for ``config``.

    Runs in one process whose configs differ only outside the step's sections (data, seed,
    bookkeeping: tests, resumed runs, sweeps over seeds) share one compiled program
    (:meth:`TrainConfig.step_key`). The state is donated: its buffers are reused for the new
    state.
    """
    return _jitted_train_step(config.step_key(), mesh)


def cpu_compiler_options(crop_hw: tuple[int, int], padding: int = DEFAULT_PADDING) -> dict:
    """The XLA:CPU options a training step on ``crop_hw`` images is compiled with
    (:func:`sand_jax.nn.precision.compiler_options`, gradient programs)."""
    return compiler_options(crop_hw, padding=padding, gradient=True, backend="cpu")


@functools.lru_cache(maxsize=8)
def _jitted_train_step(config: TrainConfig, mesh: Mesh):
    replicated = state_sharding(mesh)
    on_cpu = mesh.devices.flat[0].platform == "cpu"
    return jax.jit(
        _step_fn(config),
        in_shardings=(replicated, batch_sharding(mesh), replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
        compiler_options=cpu_compiler_options(config.crop_hw) if on_cpu else None,
    )
