"""The short held-out evaluation that closes a training run (paper table 1 metrics).

Held-out data only: the bundled Middlebury pair in both directions (never trained on) and
homography pairs of the held-out photos. ``eval.distances`` computes the full table with
baselines; this is the quick look printed at the end of ``python -m train.main``.
"""

from __future__ import annotations

from typing import Any, Callable

import jax

import sand_jax
from sand_jax.data.homography import HomographyPairs
from sand_jax.data.middlebury import middlebury_pairs
from sand_jax.data.photos import HELDOUT_PHOTOS
from sand_jax.evaluation import evaluate_distances
from train.config import TrainConfig

# Fixed, so that every run is scored on the very same pairs, points and negatives.
EVAL_SEED = 20190616
HOMOGRAPHY_EVAL_HW = (240, 320)


def heldout_sets(n_points: int) -> dict[str, list]:
    """``{'middlebury': [...], 'photos': [...]}`` lists of PairRecords."""
    photos = HomographyPairs(HELDOUT_PHOTOS, crop_hw=HOMOGRAPHY_EVAL_HW, n_positives=n_points)
    return {
        "middlebury": middlebury_pairs(scale=0.5, n_positives=n_points, seed=EVAL_SEED),
        "photos": [photos.get(EVAL_SEED, i) for i in range(len(HELDOUT_PHOTOS))],
    }


def evaluate_heldout(
    variables: dict[str, Any], config: TrainConfig, *, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Distance statistics of the trained model on the held-out sets, logged and returned."""
    def dense_fn(image):
        dense = sand_jax.features(variables, image)
        # Score what the loss saw: per-group unit descriptors when trained with them.
        return sand_jax.normalize_groups(dense, config.group_sizes) if config.l2_normalize else dense

    results = {}
    for name, records in heldout_sets(config.eval_points).items():
        stats = evaluate_distances(
            dense_fn, records, key=jax.random.key(EVAL_SEED), n_negatives=config.negatives
        )
        results[name] = stats
        log(f"held-out {name}: " + ", ".join(
            f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()))
    return results
