"""The held-out evaluation protocol, in one place for the trainer and the evaluation scripts.

A training run's closing scores, its learning curves and ``python -m eval.distances`` must be
the same measurement; they are, by construction, because all of them take from here:

- ``EVAL_SEED``: every held-out pair, its points and its negatives come from this fixed seed,
  so every run and every report is scored on the very same data;
- the held-out sets: the bundled Middlebury motorcycle pair (both directions, half resolution)
  and homography pairs of the held-out photos (:func:`middlebury_set`, :func:`homography_set`,
  :func:`heldout_sets`);
- the dense function of a run is its :class:`sand_jax.models.Model`'s
  (:meth:`~sand_jax.models.Model.dense`): what the loss saw, i.e. per-group unit descriptors
  when the run trained with ``l2_normalize``.

A run's identity (its channel groups and its step-0 network, rebuilt from its seed and config
alone) is :mod:`sand_jax.models`' (:func:`~sand_jax.models.channel_groups`,
:func:`~sand_jax.models.run_keys`, :func:`~sand_jax.models.initial_variables`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from sand_jax.data.homography import HomographyPairs
from sand_jax.data.middlebury import MiddleburySource, middlebury_pairs
from sand_jax.data.photos import HELDOUT_PHOTOS
from sand_jax.data.record import PairRecord, PairSource
from sand_jax.evaluation.distances import evaluate_distances

__all__ = [
    "ALL_GT_MARGIN",
    "EVAL_SEED",
    "HOMOGRAPHY_EVAL_HW",
    "MIDDLEBURY_SCALE",
    "heldout_sets",
    "homography_set",
    "middlebury_all_gt_set",
    "middlebury_set",
    "score",
    "source_set",
]

EVAL_SEED = 20190616
HOMOGRAPHY_EVAL_HW = (240, 320)
MIDDLEBURY_SCALE = 0.5


def middlebury_set(n_points: int, *, scale: float = MIDDLEBURY_SCALE, seed: int = EVAL_SEED) -> list[PairRecord]:
    """The Middlebury motorcycle pair, left->right and right->left, ``n_points`` positives."""
    return middlebury_pairs(scale=scale, n_positives=n_points, seed=seed)


ALL_GT_MARGIN = 20.0  # px: the all-ground-truth Middlebury protocol's border


def middlebury_all_gt_set(n_points: int, *, seed: int = EVAL_SEED) -> list[PairRecord]:
    """The Middlebury pair as a protocol that scores wherever the ground truth has a
    disparity: half size, occluded GT pixels included, matches at least ``ALL_GT_MARGIN`` px
    inside both images, both directions. A network that is globally distinctive everywhere
    scores high here; one that learned to separate occluded content from its GT match does
    not (their ``positive`` is not visible)."""
    source = MiddleburySource(scale=MIDDLEBURY_SCALE, n_positives=n_points, include_occluded=True,
                              margin=ALL_GT_MARGIN)
    return [source.get(seed, 0), source.get(seed, 1)]


def homography_set(
    n_points: int,
    *,
    photos: Sequence[str] | Sequence[np.ndarray] = HELDOUT_PHOTOS,
    crop_hw: tuple[int, int] = HOMOGRAPHY_EVAL_HW,
    pairs_per_photo: int = 1,
    seed: int = EVAL_SEED,
) -> list[PairRecord]:
    """Homography pairs of the held-out photos (or of the given images), ``n_points`` each."""
    source = HomographyPairs(photos, crop_hw=tuple(crop_hw), n_positives=n_points)
    return [source.get(seed, i) for i in range(len(photos) * pairs_per_photo)]


def source_set(source: PairSource, count: int, *, seed: int = EVAL_SEED) -> list[PairRecord]:
    """``count`` records of any source drawn with the evaluation seed (for a training source:
    pairs of the training distribution that training, with its own seed, does not draw)."""
    return [source.get(seed, i) for i in range(count)]


def heldout_sets(n_points: int) -> dict[str, list[PairRecord]]:
    """``{'middlebury': [...], 'photos': [...]}``: the sets a training run is scored on."""
    return {"middlebury": middlebury_set(n_points), "photos": homography_set(n_points)}


def score(
    dense_fn: Callable[[np.ndarray], Any],
    sets: Mapping[str, Sequence[PairRecord]],
    *,
    n_negatives: int,
    seed: int = EVAL_SEED,
) -> dict[str, dict[str, Any]]:
    """Table-1 distance statistics (:func:`sand_jax.evaluation.distances.evaluate_distances`) of one
    network on every named set, with the negatives drawn from ``seed``."""
    return {
        name: evaluate_distances(dense_fn, records, key=jax.random.key(seed), n_negatives=n_negatives)
        for name, records in sets.items()
    }
