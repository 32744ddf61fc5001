"""Semantic segmentation on the stereo cost volume (paper section 4: "only the final layer is
modified to produce an output with the desired number of segmentation classes").

:class:`SegmentationNet` is :class:`~sand_jax.heads.hourglass.DisparityNet`'s trunk (the
concatenation volume and the stacked hourglass with its skips) with classifiers of
``n_classes`` channels instead of one. Where the paper is silent:

- the per-voxel class scores ``(B, D', H', W', K)`` become per-pixel logits by their **mean
  over the disparity axis** (each pixel's evidence from every depth hypothesis; a max would
  pass gradient to one level only), then a bilinear align-corners upsample to ``(H, W)``,
  matching the disparity head's upsampling;
- the three intermediate outputs are kept and weighted in the loss as PSMNet weights its
  disparities (:func:`sand_jax.heads.losses.segmentation_loss`).

Also here: the confusion matrix and IoU of a labelling (NumPy, for evaluation).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax.heads.cost_volume import POOLINGS, cost_volume
from sand_jax.heads.hourglass import StackedHourglass, check_sizes
from sand_jax.heads.losses import IGNORE_LABEL
from sand_jax.nn.resample import resize_align_corners

__all__ = ["SegmentationNet", "confusion_matrix", "iou"]


class SegmentationNet(nn.Module):
    """Features of a rectified pair -> per-pixel class logits of the left image.

    Attributes:
      n_classes: ``K``.
      max_disparity, width, downsample, pooling, conv_impl: as
        :class:`~sand_jax.heads.hourglass.DisparityNet`.

    ``__call__(f1, f2, skip=None, train=False)`` with ``f1``, ``f2`` ``(B, H, W, C)`` returns
    ``(3, B, H, W, K)`` logits, the three intermediate outputs (the last is the prediction).
    """

    n_classes: int
    max_disparity: int = 192
    width: int = 32
    downsample: int = 4
    pooling: str = "average"
    conv_impl: str = "matmul"

    @nn.compact
    def __call__(self, f1: jax.Array, f2: jax.Array, skip: jax.Array | None = None, train: bool = False) -> jax.Array:
        if f1.ndim != 4 or f1.shape != f2.shape:
            raise ValueError(f"SegmentationNet: f1, f2 must be equal (B, H, W, C); got {f1.shape} and {f2.shape}")
        if self.n_classes < 2:
            raise ValueError(f"SegmentationNet: n_classes must be >= 2; got {self.n_classes}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"SegmentationNet: pooling {self.pooling!r} is not one of {POOLINGS}")
        b, h, w, _ = f1.shape
        check_sizes((h, w), self.max_disparity, self.downsample)
        volume = cost_volume(f1, f2, self.max_disparity, downsample=self.downsample, pooling=self.pooling)
        outputs = StackedHourglass(self.width, self.n_classes, conv_impl=self.conv_impl, name="hourglass")(volume, skip, train)
        return jnp.stack([resize_align_corners(o.mean(axis=1), (h, w)) for o in outputs])


def confusion_matrix(pred: np.ndarray, labels: np.ndarray, n_classes: int, *, ignore_label: int = IGNORE_LABEL) -> np.ndarray:
    """``(K, K)`` int64 counts, row = true class, column = predicted class, over the pixels of
    ``labels`` in ``[0, K)`` (``ignore_label`` and other ids are left out).

    Args:
      pred: ``(...)`` int predicted classes in ``[0, K)``.
      labels: ``(...)`` int ground truth, the same shape.
    """
    pred, labels = np.asarray(pred), np.asarray(labels)
    if pred.shape != labels.shape:
        raise ValueError(f"confusion_matrix: pred {pred.shape} and labels {labels.shape} differ in shape")
    keep = (labels >= 0) & (labels < n_classes) & (labels != ignore_label)
    p, t = pred[keep].astype(np.int64), labels[keep].astype(np.int64)
    if p.size and (p.min() < 0 or p.max() >= n_classes):
        raise ValueError(f"confusion_matrix: predictions must lie in [0, {n_classes}); got {p.min()}..{p.max()}")
    return np.bincount(t * n_classes + p, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def iou(confusion: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-class IoU ``TP / (TP + FP + FN)`` in % (NaN for a class absent from both ground truth
    and prediction) and their mean over the classes that are not NaN (mIoU)."""
    c = np.asarray(confusion, np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"iou: confusion must be (K, K); got {c.shape}")
    tp = np.diag(c)
    union = c.sum(0) + c.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        per_class = np.where(union > 0, 100.0 * tp / union, np.nan)
    present = np.isfinite(per_class)
    return per_class, float(per_class[present].mean()) if present.any() else float("nan")
