"""Losses of the cost-volume heads: smooth-L1 on valid disparities, cross-entropy with an
ignore label, each summed over the hourglass's intermediate outputs with PSMNet's weights."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

__all__ = ["IGNORE_LABEL", "PSMNET_LOSS_WEIGHTS", "cross_entropy", "disparity_loss", "segmentation_loss", "smooth_l1"]

# PSMNet (main.py, finetune.py): 0.5 * loss(pred1) + 0.7 * loss(pred2) + 1.0 * loss(pred3).
PSMNET_LOSS_WEIGHTS = (0.5, 0.7, 1.0)
IGNORE_LABEL = 255  # Cityscapes / KITTI semantics convention for unlabelled pixels


def smooth_l1(pred: jax.Array, target: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean Huber loss (PyTorch's ``smooth_l1_loss``, beta 1) over the valid pixels.

    ``0.5 e^2`` for ``|e| < 1``, else ``|e| - 0.5``, with ``e = pred - target``; ``pred``,
    ``target`` and ``valid`` (bool) have one shape. Invalid pixels (their target may be NaN or
    inf) contribute nothing; with no valid pixel the loss is 0 (PSMNet's would be NaN).
    """
    if pred.shape != target.shape or valid.shape != pred.shape:
        raise ValueError(f"smooth_l1: pred, target, valid must have one shape; got {pred.shape}, {target.shape}, {valid.shape}")
    e = jnp.abs(pred - jnp.where(valid, target, pred))  # a NaN target must not reach the gradient
    huber = jnp.where(e < 1.0, 0.5 * e * e, e - 0.5)
    n = jnp.sum(valid)
    return jnp.sum(jnp.where(valid, huber, 0.0)) / jnp.maximum(n, 1)


def _weights(n: int, weights: Sequence[float]) -> tuple[float, ...]:
    if len(weights) != n:
        raise ValueError(f"need one loss weight per output ({n}); got {tuple(weights)}")
    return tuple(float(w) for w in weights)


def disparity_loss(
    preds: jax.Array, target: jax.Array, valid: jax.Array, *, weights: Sequence[float] = PSMNET_LOSS_WEIGHTS
) -> jax.Array:
    """``sum_k weights[k] * smooth_l1(preds[k], target, valid)``.

    Args:
      preds: ``(S, B, H, W)`` the hourglass's intermediate disparities.
      target: ``(B, H, W)`` ground truth.
      valid: ``(B, H, W)`` bool (e.g. ``0 < target < max_disparity`` and finite, as PSMNet's
        ``mask``).
      weights: ``S`` weights (PSMNet's 0.5, 0.7, 1.0).
    """
    if preds.ndim != target.ndim + 1:
        raise ValueError(f"disparity_loss: preds (S, B, H, W) and target (B, H, W); got {preds.shape} and {target.shape}")
    w = _weights(preds.shape[0], weights)
    return sum(wk * smooth_l1(preds[k], target, valid) for k, wk in enumerate(w))


def cross_entropy(logits: jax.Array, labels: jax.Array, *, ignore_label: int = IGNORE_LABEL) -> jax.Array:
    """Mean softmax cross-entropy over the labelled pixels.

    Args:
      logits: ``(..., K)`` class scores.
      labels: ``(...)`` int class ids in ``[0, K)``; pixels labelled ``ignore_label`` (and, since
        a traced array cannot raise, any id outside ``[0, K)``) are left out.
      ignore_label: the id of unlabelled pixels.

    Returns:
      A scalar; 0 where no pixel is labelled.
    """
    if logits.shape[:-1] != labels.shape:
        raise ValueError(f"cross_entropy: logits (..., K) and labels (...) disagree: {logits.shape} and {labels.shape}")
    k = logits.shape[-1]
    labels = labels.astype(jnp.int32)
    keep = (labels != ignore_label) & (labels >= 0) & (labels < k)
    logp = jax.nn.log_softmax(logits, axis=-1)
    picked = jnp.take_along_axis(logp, jnp.where(keep, labels, 0)[..., None], axis=-1)[..., 0]
    return -jnp.sum(jnp.where(keep, picked, 0.0)) / jnp.maximum(jnp.sum(keep), 1)


def segmentation_loss(
    logits: jax.Array, labels: jax.Array, *, weights: Sequence[float] = PSMNET_LOSS_WEIGHTS,
    ignore_label: int = IGNORE_LABEL,
) -> jax.Array:
    """``sum_k weights[k] * cross_entropy(logits[k], labels)`` over the ``S`` intermediate
    outputs ``logits (S, B, H, W, K)``, ``labels (B, H, W)`` (PSMNet's deep supervision,
    carried over to the class head)."""
    if logits.ndim != labels.ndim + 2:
        raise ValueError(f"segmentation_loss: logits (S, B, H, W, K) and labels (B, H, W); got {logits.shape} and {labels.shape}")
    w = _weights(logits.shape[0], weights)
    return sum(wk * cross_entropy(logits[k], labels, ignore_label=ignore_label) for k, wk in enumerate(w))
