"""Using a trained head: building it from a run's config, whole-image prediction, reading a
``train.disparity`` run, and the disparity scores (EPE, bad-pixel rates, KITTI D1).

Run directories of ``python -m train.disparity`` are Orbax runs in the layout of
:mod:`sand_jax.checkpoint`; their state holds the SAND branch under ``variables`` (so
:func:`sand_jax.checkpoint.load` reads a run's fine-tuned features like any training run's)
and the head under ``head``; the stored config names the head (``task``, ``max_disparity``,
``width``, ``pooling``, ``skip``, ``n_classes``).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import checkpoint
from sand_jax.models import Model
from sand_jax.evaluation import metrics
from sand_jax.heads.cost_volume import downsample_features
from sand_jax.heads.hourglass import DisparityNet
from sand_jax.heads.segmentation import SegmentationNet

__all__ = ["HeadRun", "d1_error", "disparity_scores", "head_from_config", "load_run", "predict"]

DOWNSAMPLE = 4  # the volume's scale, as PSMNet


def head_from_config(config: Mapping[str, Any], *, max_disparity: int | None = None) -> nn.Module:
    """The head a run's config describes (``max_disparity`` overrides the trained range: every
    layer is convolutional along disparity, so a head runs over more levels than it saw)."""
    try:
        d = int(max_disparity or config["max_disparity"])
        common = dict(max_disparity=d, width=int(config["width"]), pooling=str(config["pooling"]),
                      conv_impl=str(config.get("conv_impl", "matmul")))
        if config["task"] == "segmentation":
            return SegmentationNet(n_classes=int(config["n_classes"]), **common)
        if config["task"] == "disparity":
            return DisparityNet(distance_prior=bool(config.get("distance_prior", False)),
                                disparity_levels=str(config.get("disparity_levels", "align_corners")), **common)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"head_from_config: not a train.disparity config ({type(e).__name__}: {e})") from None
    raise ValueError(f"head_from_config: unknown task {config['task']!r}")


@functools.lru_cache(maxsize=16)
def _apply_fn(net: nn.Module, skip: bool):
    def apply(variables, f1, f2):
        s = downsample_features(f1, net.downsample, pooling=net.pooling) if skip else None
        return net.apply(variables, f1, f2, s, train=False)[-1]

    return jax.jit(apply)


def predict(net: nn.Module, variables: Any, f1: np.ndarray, f2: np.ndarray, *, skip: bool) -> np.ndarray:
    """The head's final output for a whole pair of feature maps of any size.

    The maps are padded at the bottom and right (edge values) to multiples of
    ``4 * net.downsample`` and the output is cropped back.

    Args:
      net: a :class:`DisparityNet` or :class:`SegmentationNet`.
      variables: its ``{'params', 'batch_stats'}`` (inference-mode BN).
      f1, f2: ``(H, W, C)`` left and right features.
      skip: whether the head was trained with the early-feature skip.

    Returns:
      ``(H, W)`` float32 disparity, or ``(H, W, K)`` logits.
    """
    f1, f2 = np.asarray(f1, np.float32), np.asarray(f2, np.float32)
    if f1.ndim != 3 or f1.shape != f2.shape:
        raise ValueError(f"predict: f1, f2 must be equal (H, W, C); got {f1.shape} and {f2.shape}")
    h, w, _ = f1.shape
    unit = 4 * net.downsample
    ph, pw = -h % unit, -w % unit
    pad = lambda f: np.pad(f, ((0, ph), (0, pw), (0, 0)), mode="edge")[None]  # noqa: E731
    out = _apply_fn(net, bool(skip))(variables, jnp.asarray(pad(f1)), jnp.asarray(pad(f2)))
    return np.asarray(out[0, :h, :w], np.float32)


def d1_error(pred: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray, pred_valid: np.ndarray | None = None) -> float:
    """KITTI 2015's D1: the percentage of valid ground-truth pixels whose error exceeds both
    3 px and 5 % of the true disparity (pixels without a prediction count as outliers)."""
    pred, gt, gv = np.asarray(pred, np.float64), np.asarray(gt, np.float64), np.asarray(gt_valid, bool)
    if pred.shape != gt.shape or gv.shape != gt.shape:
        raise ValueError(f"d1_error: pred, gt and gt_valid must share one (H, W); got {pred.shape}, {gt.shape}, {gv.shape}")
    gv = gv & np.isfinite(gt)
    pv = np.isfinite(pred) if pred_valid is None else np.asarray(pred_valid, bool) & np.isfinite(pred)
    if not gv.any():
        return float("nan")
    err = np.where(pv, np.abs(pred - np.where(gv, gt, 0.0)), np.inf)[gv]
    return float(100.0 * np.mean((err > 3.0) & (err > 0.05 * gt[gv])))


def disparity_scores(pred: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray, pred_valid: np.ndarray | None = None) -> dict[str, float]:
    """``{'epe', 'bad_1', 'bad_2', 'bad_3', 'd1', 'density'}`` over ``gt_valid`` pixels
    (bad-pixel rates and D1 in %, unpredicted pixels counted bad; EPE over predicted ones)."""
    rates = metrics.bad_pixel_rates(pred, gt, thresholds=(1.0, 2.0, 3.0), gt_valid=gt_valid, pred_valid=pred_valid)
    epe, density = metrics.end_point_error(pred, gt, gt_valid=gt_valid, pred_valid=pred_valid)
    return {"epe": epe, "bad_1": float(rates[0]), "bad_2": float(rates[1]), "bad_3": float(rates[2]),
            "d1": d1_error(pred, gt, gt_valid, pred_valid), "density": density}


class HeadRun(NamedTuple):
    """A loaded ``train.disparity`` checkpoint: its SAND branch as a
    :class:`sand_jax.models.Model` (whose ``config`` is the run's stored config, with ``step``)
    and the ``head`` variables."""

    model: Model
    head: Any

    @property
    def config(self) -> Mapping[str, Any]:
        return self.model.config

    @property
    def task(self) -> str:
        """``'disparity'`` or ``'segmentation'``."""
        return str(self.config["task"])

    @property
    def skip(self) -> bool:
        """Whether the head adds the cost volume's skip connection (as it was trained)."""
        return bool(self.config.get("skip", True))

    def net(self, max_disparity: int | None = None) -> nn.Module:
        """The head (:func:`head_from_config`, ``max_disparity`` overriding the trained range)."""
        return head_from_config(self.config, max_disparity=max_disparity)


def load_run(path: str | os.PathLike, step: int | None = None) -> HeadRun:
    """Reads a ``train.disparity`` run directory (its latest checkpoint, or ``step``) or one of
    its ``checkpoints/<step>`` folders through :func:`sand_jax.checkpoint.load_state` (kind
    ``disparity``, every array checked against its digest). Raises
    :class:`sand_jax.checkpoint.CheckpointError` for anything else."""
    state, config = checkpoint.load_state(path, step, kind="disparity", keys=("variables", "head"))
    head = state.get("head")
    if not isinstance(head, dict) or "params" not in head or "variables" not in state:
        raise checkpoint.CheckpointError(f"{config['run_dir']}: step {config['step']} holds no SAND and head variables")
    variables = {k: state["variables"][k] for k in ("params", "batch_stats")}
    stored = {k: v for k, v in config.items() if k != "run_dir"}
    return HeadRun(Model.of_head_run(variables, stored, path), head)
