"""Correspondence sources: every source yields the same :class:`PairRecord`.

Training sources (build them by name with :func:`build_source`): :class:`RenderedScenes`
(default, rendered 3D scenes), :class:`HomographyPairs` (bundled photos),
:class:`KittiOdometry`, :class:`DisparityPairs`, :class:`FlowPairs`, :class:`DepthPoseSource`;
:class:`Mixture` mixes any of them. Evaluation only: :class:`MiddleburySource` /
:func:`middlebury_pairs` and the ``HELDOUT_PHOTOS``. :mod:`sand_jax.data.pipeline` batches
any source for training, with the candidate rule of :mod:`sand_jax.data.sampling`.
"""

from sand_jax.data.dense_maps import DisparityPairs, FlowPairs
from sand_jax.data.depth_pose import DepthPoseSource
from sand_jax.data.homography import HomographyPairs
from sand_jax.data.kitti import KittiOdometry
from sand_jax.data.middlebury import MiddleburySource, middlebury_pairs
from sand_jax.data.mixture import Mixture
from sand_jax.data.photos import HELDOUT_PHOTOS, TRAIN_PHOTOS, load_photo
from sand_jax.data.record import DataError, PairRecord, PairSource, pad_matches
from sand_jax.data.scenes import RenderedScenes
from sand_jax.data.sources import build_source, parse_source_spec
# Safe to import eagerly: `python -m sand_jax.data.synthetic` runs the package's __main__, which
# nothing imports first (so runpy finds no copy of it in sys.modules).
from sand_jax.data.synthetic.writers import write_synthetic_depth_pose, write_synthetic_kitti

__all__ = [
    "DataError",
    "DepthPoseSource",
    "DisparityPairs",
    "FlowPairs",
    "HELDOUT_PHOTOS",
    "HomographyPairs",
    "KittiOdometry",
    "MiddleburySource",
    "Mixture",
    "PairRecord",
    "PairSource",
    "RenderedScenes",
    "TRAIN_PHOTOS",
    "build_source",
    "load_photo",
    "middlebury_pairs",
    "pad_matches",
    "parse_source_spec",
    "write_synthetic_depth_pose",
    "write_synthetic_kitti",
]

