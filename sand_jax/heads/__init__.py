"""Cost-volume heads on SAND features (paper section 4): disparity and semantic segmentation.

- :func:`cost_volume`: the concatenation volume ``[F1(x, y), F2(x - delta, y)]`` at 1/4 scale;
- :class:`StackedHourglass`: PSMNet's 3-D stacked hourglass with intermediate outputs;
- :class:`DisparityNet`: volume -> hourglass -> trilinear upsample -> soft-argmin disparity;
- :class:`SegmentationNet`: the same trunk with a ``K``-class last layer;
- losses: :func:`smooth_l1`, :func:`disparity_loss`, :func:`cross_entropy`,
  :func:`segmentation_loss` (PSMNet's weights 0.5 / 0.7 / 1.0 over the three outputs);
- :func:`confusion_matrix`, :func:`iou`, :func:`disparity_scores` (EPE, bad-1/2/3, KITTI D1)
  for evaluation; :func:`predict` on whole images, :func:`load_run` for ``train.disparity`` runs.

:mod:`sand_jax.heads.posenet` holds the PoseNet regressor of self-localisation (section 5).
"""

from sand_jax.heads import posenet
from sand_jax.heads.cost_volume import POOLINGS, cost_volume, downsample_features
from sand_jax.heads.hourglass import (
    DisparityNet,
    Hourglass,
    StackedHourglass,
    check_sizes,
    disparity_regression,
    distance_prior,
    init_net,
    level_operator,
    soft_argmin,
    upsample_volume,
)
from sand_jax.heads.inference import HeadRun, d1_error, disparity_scores, head_from_config, load_run, predict
from sand_jax.heads.losses import (
    IGNORE_LABEL,
    PSMNET_LOSS_WEIGHTS,
    cross_entropy,
    disparity_loss,
    segmentation_loss,
    smooth_l1,
)
from sand_jax.heads.segmentation import SegmentationNet, confusion_matrix, iou

__all__ = [
    "DisparityNet",
    "HeadRun",
    "Hourglass",
    "IGNORE_LABEL",
    "POOLINGS",
    "PSMNET_LOSS_WEIGHTS",
    "SegmentationNet",
    "StackedHourglass",
    "check_sizes",
    "confusion_matrix",
    "cost_volume",
    "cross_entropy",
    "d1_error",
    "disparity_loss",
    "disparity_regression",
    "distance_prior",
    "disparity_scores",
    "downsample_features",
    "head_from_config",
    "init_net",
    "iou",
    "load_run",
    "posenet",
    "predict",
    "segmentation_loss",
    "smooth_l1",
    "soft_argmin",
    "upsample_volume",
    "level_operator",
]
