"""The short held-out evaluation that closes a training run (paper table 1 metrics).

The protocol (sets, seed, dense function) is :mod:`sand_jax.evaluation.protocol`'s, shared with
``python -m eval.distances``, which computes the full table with baselines; this is the quick
look printed at the end of ``python -m train.main``.
"""

from __future__ import annotations

from typing import Any, Callable

from sand_jax import models
from sand_jax.evaluation import protocol
from train.config import TrainConfig


def evaluate_heldout(
    variables: dict[str, Any], config: TrainConfig, *, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Distance statistics of the trained model on the held-out sets, logged and returned."""
    model = models.Model.from_variables(variables, group_sizes=config.group_sizes, l2_normalize=config.l2_normalize)
    results = protocol.score(model.dense, protocol.heldout_sets(config.eval_points), n_negatives=config.negatives)
    for name, stats in results.items():
        log(f"held-out {name}: " + ", ".join(
            f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()))
    return results
