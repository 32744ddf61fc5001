"""A saved tiny SAND run for the application trainers' tests (train.disparity, train.posenet).

Not a test module (no ``test_`` prefix): imported by name, as ``torch_twin``, from ``tests/``.
"""

import jax
import numpy as np


def save_tiny_sand_run(run, n_dims: int = 4, seed: int = 0):
    """Saves an ``n_dims`` SAND branch with He-scaled NumPy weights (unit BN) to ``run`` as step
    0 and returns ``run``. NumPy draws on ``init``'s shapes: ``sand_jax.init`` itself would spend
    most of a test file's time compiling its random draws."""
    import sand_jax
    from sand_jax import checkpoint

    rng = np.random.default_rng(seed)
    abstract = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), n_dims))

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if name.endswith("['kernel']"):
            return rng.standard_normal(leaf.shape).astype(np.float32) * np.sqrt(2.0 / np.prod(leaf.shape[:-1]))
        return np.ones(leaf.shape, np.float32) if name.endswith("['var']") or name.endswith("['scale']") else np.zeros(leaf.shape, np.float32)

    checkpoint.save(run, jax.tree_util.tree_map_with_path(fill, abstract), {"n_dims": n_dims}, 0)
    return run
