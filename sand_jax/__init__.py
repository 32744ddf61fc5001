"""sand-jax: SAND dense features (Spencer, Bowden, Hadfield, CVPR 2019) in JAX and Flax.

The public surface is re-exported here; implementations live in the submodules, grouped as the
architecture table of docs/library.md says: ``sand_jax.nn`` (the network and how it computes),
``sand_jax.evaluation`` (the held-out evaluation), ``sand_jax.data`` (correspondence sources),
``sand_jax.heads`` (the applications' heads), and the method and applications at the top level.
"""

import importlib
import importlib.abc
import importlib.machinery
import sys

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
    "nn",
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

# Modules that moved into a subpackage, old dotted path -> new one. The old path stays an alias
# of the SAME module object (``sand_jax.conv is sand_jax.nn.conv``), so ``import sand_jax.conv``,
# ``from sand_jax.conv import conv2d``, ``from sand_jax import conv`` and
# ``monkeypatch.setattr(sand_jax.onednn, ...)`` all reach (and patch) the one module that the
# library itself uses. Library code imports the new paths.
_MOVED = {
    "sand_jax.conv": "sand_jax.nn.conv",
    "sand_jax.inputs": "sand_jax.nn.inputs",
    "sand_jax.network": "sand_jax.nn.network",
    "sand_jax.onednn": "sand_jax.nn.onednn",
    "sand_jax.precision": "sand_jax.nn.precision",
    "sand_jax.resample": "sand_jax.nn.resample",
    "sand_jax.baselines": "sand_jax.evaluation.baselines",
    "sand_jax.dense_matching": "sand_jax.evaluation.dense_matching",
    "sand_jax.distances": "sand_jax.evaluation.distances",
    "sand_jax.eval_points": "sand_jax.evaluation.eval_points",
    "sand_jax.keypoint_matching": "sand_jax.evaluation.keypoint_matching",
    "sand_jax.metrics": "sand_jax.evaluation.metrics",
    "sand_jax.neighbours": "sand_jax.evaluation.neighbours",
    "sand_jax.protocol": "sand_jax.evaluation.protocol",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Import hook of the old paths in ``_MOVED``: the "loader" returns the already-imported (or
    now imported) module of the new path instead of executing anything, so there is one module
    object and no shim file per alias."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in _MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        module = importlib.import_module(_MOVED[spec.name])
        # The import machinery sets ``module.__spec__`` to the alias's spec next; keep the real
        # one to put back in exec_module, so reload() and pickling see the module's own name.
        spec.loader_state = module.__spec__
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state


# First on the path, so a stale sand_jax/conv.py left by an older install cannot shadow the alias.
if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules())


def __getattr__(name: str):
    if name in _SUBMODULES or f"sand_jax.{name}" in _MOVED:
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
from sand_jax.nn.network import SandBranch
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
