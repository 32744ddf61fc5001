"""sand-jax: SAND dense features (Spencer, Bowden, Hadfield, CVPR 2019) in JAX and Flax.

The public surface is re-exported here; implementations live in the submodules.
"""

from sand_jax import (
    baselines,
    checkpoint,
    data,
    evaluation,
    geometry,
    hard_negatives,
    heads,
    losses,
    matching,
    metrics,
    mining,
    models,
    odometry,
    precision,
    pretrained,
    protocol,
    stereo,
    strategies,
    tiling,
    visualize,
)
from sand_jax._api import (
    apply_train,
    features,
    init,
    n_dims_of,
    normalize_groups,
    prepare_images,
    sample,
)
from sand_jax.network import SandBranch
from sand_jax.strategies import PRESETS, STRATEGIES, Preset, Strategy, preset

__all__ = [
    "PRESETS",
    "Preset",
    "STRATEGIES",
    "SandBranch",
    "Strategy",
    "apply_train",
    "baselines",
    "checkpoint",
    "data",
    "evaluation",
    "features",
    "geometry",
    "hard_negatives",
    "heads",
    "init",
    "losses",
    "matching",
    "metrics",
    "mining",
    "models",
    "n_dims_of",
    "normalize_groups",
    "odometry",
    "precision",
    "prepare_images",
    "preset",
    "pretrained",
    "protocol",
    "sample",
    "stereo",
    "strategies",
    "tiling",
    "visualize",
]
