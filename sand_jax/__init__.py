"""sand-jax: SAND dense features (Spencer, Bowden, Hadfield, CVPR 2019) in JAX and Flax.

The public surface is re-exported here; implementations live in the submodules.
"""

import importlib

# Submodules load on first use (PEP 562), so ``import sand_jax`` costs JAX and Flax only: no
# Orbax, OpenCV or grain until a submodule that needs them is touched (``sand_jax.checkpoint``,
# ``sand_jax.data``, ...). ``from sand_jax import checkpoint`` works as before.
_SUBMODULES = (
    "baselines",
    "checkpoint",
    "data",
    "evaluation",
    "geometry",
    "hard_negatives",
    "heads",
    "losses",
    "matching",
    "metrics",
    "mining",
    "models",
    "odometry",
    "precision",
    "pretrained",
    "protocol",
    "sgm",
    "stereo",
    "strategies",
    "tiling",
    "torch_weights",
    "visualize",
)


def __getattr__(name: str):
    if name in _SUBMODULES:
        module = importlib.import_module(f"sand_jax.{name}")
        globals()[name] = module  # later lookups skip this hook
        return module
    raise AttributeError(f"module 'sand_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SUBMODULES))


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
    "sgm",
    "stereo",
    "strategies",
    "tiling",
    "visualize",
]
