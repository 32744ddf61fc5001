"""sand-jax: SAND dense features (Spencer, Bowden, Hadfield, CVPR 2019) in JAX and Flax.

The public surface is re-exported here; implementations live in the submodules, grouped as the
architecture table of docs/library.md says: ``sand_jax.nn`` (the network and how it computes),
``sand_jax.evaluation`` (the held-out evaluation), ``sand_jax.data`` (correspondence sources),
``sand_jax.heads`` (the applications' heads), and the method and applications at the top level.
Every module has one import path, the one its file has (``sand_jax.nn.conv``,
``sand_jax.evaluation.protocol``, ...).
"""

import importlib

from sand_jax._api import (
    apply_train,
    features,
    init,
    n_dims_of,
    normalize_groups,
    prepare_images,
    sample,
    standardizes_input,
    with_input_standardization,
)
from sand_jax.nn.network import SandBranch
from sand_jax.strategies import PRESETS, STRATEGIES, Preset, Strategy, preset

# The one public list: the names above and the submodules, which load on first use (PEP 562,
# below), so that ``import sand_jax`` costs JAX and Flax only: no Orbax, OpenCV or grain until a
# submodule that needs them is touched (``sand_jax.checkpoint``, ``sand_jax.data``, ...).
__all__ = [
    "PRESETS",
    "Preset",
    "STRATEGIES",
    "SandBranch",
    "Strategy",
    "apply_train",
    "checkpoint",
    "data",
    "describe",
    "evaluation",
    "export",
    "features",
    "geometry",
    "hard_negatives",
    "heads",
    "init",
    "keypoints",
    "losses",
    "match",
    "matching",
    "mining",
    "models",
    "n_dims_of",
    "nn",
    "normalize_groups",
    "odometry",
    "prepare_images",
    "preset",
    "pretrained",
    "sample",
    "sgm",
    "standardizes_input",
    "stereo",
    "strategies",
    "tiling",
    "torch_weights",
    "visualize",
    "with_input_standardization",
]


def __getattr__(name: str):
    # Only the submodules of __all__ reach here: the functions and classes are globals already.
    if name in __all__:
        module = importlib.import_module(f"sand_jax.{name}")
        globals()[name] = module  # later lookups skip this hook
        return module
    raise AttributeError(f"module 'sand_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
