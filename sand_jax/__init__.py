"""sand-jax: SAND dense features (Spencer, Bowden, Hadfield, CVPR 2019) in JAX and Flax.

The public surface is re-exported here; implementations live in the submodules.
"""

from sand_jax import checkpoint, losses, mining, strategies
from sand_jax._api import apply_train, features, init, n_dims_of, prepare_images, sample
from sand_jax.network import SandBranch
from sand_jax.strategies import PRESETS, STRATEGIES, Preset, Strategy, preset

__all__ = [
    "PRESETS",
    "STRATEGIES",
    "Preset",
    "SandBranch",
    "Strategy",
    "apply_train",
    "checkpoint",
    "features",
    "init",
    "losses",
    "mining",
    "n_dims_of",
    "prepare_images",
    "preset",
    "sample",
    "strategies",
]
