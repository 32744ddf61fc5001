"""PoseNet on SAND features (paper section 5.3; Kendall et al., ICCV 2015): a ResNet regressor of
camera position and orientation, trained per scene.

- :class:`PoseNet`: a ResNet (BasicBlocks; ``blocks=RESNET34, width=64`` is the paper's
  ResNet34, the default is a small one for CPU runs) from an ``(B, H, W, C)`` input (SAND
  features of any ``C``, or raw images) to 7 numbers: a position offset (3) and an
  un-normalised quaternion (4); :func:`split_output` adds the scene's reference pose;
- :func:`pose_loss`: PoseNet's ``||x - x_hat|| + beta ||q - q_hat / |q_hat| ||``;
- :func:`position_error`, :func:`rotation_error_deg`: the evaluation metrics;
- :func:`predict` on a whole split, :func:`load_run` for ``train.posenet`` runs;
- :func:`recompute_batch_stats`: the regressor's batch-norm statistics over a whole split
  ("precise BN"), which ``train.posenet`` stores after its last step: with a fine-tuned SAND
  branch the inputs move every step, and the running averages lag behind them.

Quaternions are ``(w, x, y, z)``. ``q`` and ``-q`` are the same rotation: the loss takes the
smaller of the distances to ``q_hat / |q_hat|`` and to its negation (so a prediction is never
pushed across the sphere towards the "other" sign of the same rotation), and the rotation error
is ``2 acos |<q, q_hat>|``, both sign-invariant.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import checkpoint as ckpt
from sand_jax.models import Model

RESNET34 = (3, 4, 6, 3)  # BasicBlocks per stage (He et al. 2016), the paper's regressor
SMALL = (1, 1, 1, 1)  # the CPU default
OUTPUTS = 7  # position (3) + quaternion (4)
BN_MOMENTUM = 0.9  # Flax convention: running = momentum * running + (1 - momentum) * batch
_EPS = 1e-8


class BasicBlock(nn.Module):
    """ResNet's two 3x3 convolutions with batch norm and an identity (or 1x1 projection) skip."""

    features: int
    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        norm = lambda: nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM)  # noqa: E731
        y = nn.Conv(self.features, (3, 3), strides=self.stride, padding=1, use_bias=False)(x)
        y = nn.relu(norm()(y))
        y = nn.Conv(self.features, (3, 3), padding=1, use_bias=False)(y)
        y = norm()(y)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = norm()(nn.Conv(self.features, (1, 1), strides=self.stride, use_bias=False)(x))
        return nn.relu(x + y)


class PoseNet(nn.Module):
    """ResNet regressor ``(B, H, W, C) -> (B, 7)``.

    Attributes:
      blocks: BasicBlocks per stage; stage ``i`` has ``width * 2**i`` channels and halves the
        resolution (but the first). :data:`RESNET34` with ``width=64`` is ResNet34.
      width: channels of the stem and the first stage.
    """

    blocks: tuple[int, ...] = SMALL
    width: int = 16

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        if x.ndim != 4:
            raise ValueError(f"PoseNet input must be (B, H, W, C); got shape {x.shape}")
        x = nn.Conv(self.width, (7, 7), strides=2, padding=3, use_bias=False)(x)
        x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM)(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for i, n in enumerate(self.blocks):
            for j in range(n):
                x = BasicBlock(self.width * 2**i, stride=2 if (i > 0 and j == 0) else 1)(x, train)
        x = jnp.mean(x, axis=(1, 2))
        # Zero-initialised: the first prediction is the scene's reference pose (split_output),
        # not a random one metres away, so Adam's bounded steps need not travel there.
        return nn.Dense(OUTPUTS, kernel_init=nn.initializers.zeros)(x)


def split_output(out: jax.Array, position_ref: jax.Array, quaternion_ref: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(B, 7)`` network output -> ``(positions (B, 3), quaternions (B, 4))``: the output is an
    offset from the scene's reference pose (e.g. the training mean position and mean
    orientation), the quaternion not yet normalised."""
    out = jnp.asarray(out)
    if out.ndim != 2 or out.shape[-1] != OUTPUTS:
        raise ValueError(f"output must be (B, {OUTPUTS}); got shape {out.shape}")
    return out[:, :3] + jnp.asarray(position_ref), out[:, 3:] + jnp.asarray(quaternion_ref)


def normalize_quaternions(q: jax.Array) -> jax.Array:
    """``(..., 4)`` -> unit length (a zero quaternion stays zero rather than becoming NaN)."""
    q = jnp.asarray(q)
    return q / jnp.maximum(safe_norm(q)[..., None], _EPS)


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """``||v||_2`` along ``axis`` whose gradient at ``v = 0`` is 0 rather than NaN (the plain
    norm's is ``v / ||v|| = 0 / 0``): the same values, and an exact prediction (a scene whose
    cameras share one centre, a one-image split) trains on."""
    sq = jnp.sum(jnp.square(v), axis=axis)
    zero = sq == 0  # NaN is not zero: a NaN input stays NaN
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def pose_loss(
    x_hat: jax.Array, q_hat: jax.Array, x: jax.Array, q: jax.Array, *, beta: float
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PoseNet's loss, the batch mean of ``||x - x_hat||_2 + beta ||q - q_hat / |q_hat| ||_2``.

    Args:
      x_hat, q_hat: predicted positions ``(B, 3)`` and quaternions ``(B, 4)`` (any length).
      x, q: true positions ``(B, 3)`` and unit quaternions ``(B, 4)``.
      beta: the weight of the orientation term (PoseNet: 120-750 outdoors, per scene).

    Returns:
      ``(loss, {'position', 'orientation'})``: the scalar loss and its two batch-mean terms.
      The orientation term is ``min(||q - n||, ||q + n||)`` with ``n = q_hat / |q_hat|``:
      ``q`` and ``-q`` are the same rotation. The norms are :func:`safe_norm`: the gradient
      is finite at an exact prediction.
    """
    x_hat, q_hat, x, q = (jnp.asarray(a, jnp.float32) for a in (x_hat, q_hat, x, q))
    if x_hat.shape != x.shape or x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"positions must both be (B, 3); got {x_hat.shape} and {x.shape}")
    if q_hat.shape != q.shape or q.shape != (x.shape[0], 4):
        raise ValueError(f"quaternions must both be (B, 4) with B = {x.shape[0]}; got {q_hat.shape} and {q.shape}")
    n = normalize_quaternions(q_hat)
    position = safe_norm(x - x_hat)
    orientation = jnp.minimum(safe_norm(q - n), safe_norm(q + n))
    terms = {"position": position.mean(), "orientation": orientation.mean()}
    return terms["position"] + beta * terms["orientation"], terms


def position_error(x_hat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Euclidean distances ``(N,)`` between positions ``(N, 3)`` (the scene's unit, metres)."""
    x_hat, x = np.asarray(x_hat, np.float64), np.asarray(x, np.float64)
    if x_hat.shape != x.shape or x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"positions must both be (N, 3); got {x_hat.shape} and {x.shape}")
    return np.linalg.norm(x_hat - x, axis=-1)


def rotation_error_deg(q_hat: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The angle ``(N,)`` in degrees of the rotation between quaternions ``(N, 4)`` (any length,
    either sign): ``2 atan2(|v|, |s|)`` of the relative quaternion ``conj(q) q_hat = (s, v)``,
    which equals ``2 acos |<q, q_hat>|`` but keeps its precision near 0 degrees."""
    q_hat, q = np.asarray(q_hat, np.float64), np.asarray(q, np.float64)
    if q_hat.shape != q.shape or q.ndim != 2 or q.shape[-1] != 4:
        raise ValueError(f"quaternions must both be (N, 4); got {q_hat.shape} and {q.shape}")
    norms = np.linalg.norm(q_hat, axis=-1) * np.linalg.norm(q, axis=-1)
    if np.any(norms == 0):
        raise ValueError("rotation_error_deg: a quaternion is zero")
    s = np.sum(q * q_hat, axis=-1)  # the scalar part of conj(q) q_hat
    w1, v1, w2, v2 = q[:, :1], q[:, 1:], q_hat[:, :1], q_hat[:, 1:]
    v = w1 * v2 - w2 * v1 - np.cross(v1, v2)  # its vector part
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(s)))


# ------------------------------------------------------------------------------ inference


@functools.lru_cache(maxsize=8)
def _apply_fn(blocks: tuple[int, ...], width: int):
    net = PoseNet(tuple(blocks), int(width))

    @jax.jit
    def apply(head, reference, inputs):
        x_hat, q_hat = split_output(net.apply(head, inputs, train=False), reference["position"], reference["quaternion"])
        return x_hat, normalize_quaternions(q_hat)

    return apply


def predict(
    head: Any, reference: Mapping[str, Any], inputs: np.ndarray, *, blocks: Sequence[int], width: int, chunk: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``inputs (N, H, W, C)`` (features or images) by a :class:`PoseNet` of
    ``blocks``/``width`` with variables ``head`` (inference-mode batch norm) and the scene's
    ``reference {'position' (3,), 'quaternion' (4,)}``: ``(positions (N, 3), unit quaternions
    (N, 4))`` as float64, computed ``chunk`` inputs at a time (the last chunk padded, so every
    call reuses one compiled function)."""
    inputs = np.asarray(inputs, np.float32)
    if inputs.ndim != 4 or len(inputs) == 0:
        raise ValueError(f"inputs must be (N, H, W, C) with N >= 1; got shape {inputs.shape}")
    apply = _apply_fn(tuple(int(b) for b in blocks), int(width))
    xs, qs = [], []
    for i in range(0, len(inputs), chunk):
        part = inputs[i:i + chunk]
        padded = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)]) if len(part) < chunk else part
        x_hat, q_hat = apply(head, reference, padded)
        xs.append(np.asarray(x_hat)[:len(part)])
        qs.append(np.asarray(q_hat)[:len(part)])
    return np.concatenate(xs).astype(np.float64), np.concatenate(qs).astype(np.float64)


@functools.lru_cache(maxsize=8)
def _batch_moments_fn(blocks: tuple[int, ...], width: int):
    net = PoseNet(tuple(blocks), int(width))

    @jax.jit
    def moments(head, inputs):
        # From zero running statistics, one training-mode pass leaves (1 - momentum) times this
        # batch's mean and (biased) variance in every batch-norm layer.
        zero = jax.tree.map(jnp.zeros_like, head["batch_stats"])
        _, updates = net.apply({"params": head["params"], "batch_stats": zero}, inputs, train=True,
                               mutable=["batch_stats"])
        return jax.tree.map(lambda a: a / (1.0 - BN_MOMENTUM), updates["batch_stats"])

    return moments


def recompute_batch_stats(
    head: Any, inputs: np.ndarray, *, blocks: Sequence[int], width: int, batch_size: int, order: np.ndarray | None = None
) -> Any:
    """``head`` with every batch-norm layer's running statistics replaced by those of the whole
    of ``inputs (N, H, W, C)`` ("precise BN", Wu & Johnson 2021): the network runs in training
    mode on consecutive batches of ``batch_size`` inputs (in ``order``, a permutation of
    ``range(N)``, default the given order; a remainder under ``batch_size`` is left out, so every
    batch is of the training size), and each layer gets the mean of the batch means and the
    variance of all its inputs (the mean of ``var_b + mean_b**2`` minus the mean squared). In
    the first layer that is exactly the population's mean and variance; deeper layers see the
    earlier ones normalised by batch statistics, as in training."""
    inputs = np.asarray(inputs, np.float32)
    if inputs.ndim != 4 or len(inputs) < batch_size or batch_size < 1:
        raise ValueError(f"inputs must be (N, H, W, C) with N >= batch_size = {batch_size}; got shape {inputs.shape}")
    order = np.arange(len(inputs)) if order is None else np.asarray(order)
    if sorted(order.tolist()) != list(range(len(inputs))):
        raise ValueError("order must be a permutation of range(N)")
    moments = _batch_moments_fn(tuple(int(b) for b in blocks), int(width))
    batches = [jax.device_get(moments(head, inputs[order[i:i + batch_size]]))
               for i in range(0, len(inputs) - batch_size + 1, batch_size)]
    stats = _population(batches)
    return {**head, "batch_stats": jax.tree.map(lambda new, old: jnp.asarray(new, jnp.asarray(old).dtype),
                                                stats, head["batch_stats"])}


def _population(batches: list[Any]) -> Any:
    """Per-batch ``{'mean', 'var'}`` trees (equal batch sizes) -> those of their union."""
    first = batches[0]
    if set(first) == {"mean", "var"}:
        m = np.stack([np.asarray(b["mean"], np.float64) for b in batches])
        v = np.stack([np.asarray(b["var"], np.float64) for b in batches])
        mean = m.mean(0)
        return {"mean": mean, "var": np.maximum((v + m ** 2).mean(0) - mean ** 2, 0.0)}
    return {k: _population([b[k] for b in batches]) for k in first}


class PoseRun(NamedTuple):
    """A loaded ``train.posenet`` checkpoint: its SAND branch as a :class:`sand_jax.models.Model`
    (None for the raw-image regressor), the ``head`` variables, the scene's ``reference`` pose,
    the stored ``config`` (with ``step``; also the model's ``config``)."""

    model: Model | None
    head: Any
    reference: Any
    config: dict[str, Any]


def load_run(path: str | os.PathLike, step: int | None = None) -> PoseRun:
    """Reads a ``train.posenet`` run directory (its latest checkpoint, or ``step``) or one of its
    ``checkpoints/<step>`` folders through :func:`sand_jax.checkpoint.load_state` (kind
    ``posenet``, every array checked against its digest). Raises
    :class:`sand_jax.checkpoint.CheckpointError` (one line) for anything else."""
    state, config = ckpt.load_state(path, step, kind="posenet", keys=("variables", "head", "reference"))
    if "head" not in state or "reference" not in state:
        raise ckpt.CheckpointError(f"{config['run_dir']}: step {config['step']} holds no regressor and reference pose")
    stored = {k: v for k, v in config.items() if k != "run_dir"}
    model = Model.of_head_run(state["variables"], stored, path) if state.get("variables") is not None else None
    return PoseRun(model, state["head"], state["reference"], stored)
