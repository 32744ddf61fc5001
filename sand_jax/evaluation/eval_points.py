"""What every evaluation shares: the method protocol and the points all methods are scored on.

A *method* is anything with the descriptor protocol of :mod:`sand_jax.evaluation.baselines` (see
:class:`Method`); :class:`DenseModel` wraps a network (any ``image -> dense`` function) in it, so
the SAND network and the ORB/SIFT/patch baselines are evaluated by the same code.

Fairness: :func:`draw_points` draws the negatives of every valid positive once, from a fixed key,
with the project's miner (:func:`sand_jax.mining.mine`), and every method is then scored on
exactly these points. The default strategies are those of table 1 of Spencer et al.,
"Scale-Adaptive Neural Dense Features", CVPR 2019: global negatives drawn from the whole image,
``(0, inf)``, and local ones within 25 px of the true match, ``(0, 25)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol

import jax
import numpy as np

from sand_jax import mining
from sand_jax.evaluation.baselines import bilinear
from sand_jax.data.record import PairRecord

__all__ = [
    "DEFAULT_STRATEGIES",
    "DenseModel",
    "EvalPoints",
    "Method",
    "check_records",
    "draw_points",
]

# Paper table 1: global (0, inf) and local (0, 25 px) negatives.
DEFAULT_STRATEGIES: dict[str, tuple[float, float]] = {"global": (0.0, math.inf), "local": (0.0, 25.0)}


class Method(Protocol):
    """The descriptor protocol every evaluated method follows.

    Attributes:
      name: row label.
      binary: True for packed-bit descriptors (uint8, compared by Hamming distance); False for
        float descriptors (compared by Euclidean distance).
    """

    name: str
    binary: bool

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3)``, ``points (M, 2)`` (x, y) -> ``(values (M, D), valid (M,) bool)``."""
        ...

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3)`` -> ``(values (H, W, D), valid (H, W) bool)``, one per pixel."""
        ...


@dataclasses.dataclass(frozen=True)
class DenseModel:
    """A dense descriptor network as a method.

    Attributes:
      dense_fn: ``image (H, W, 3) float in [0, 1] -> (H, W, C)`` descriptors (e.g.
        ``lambda im: sand_jax.features(variables, im)``).
      name: row label.
      binary: always False (float descriptors).
    """

    dense_fn: Callable[[np.ndarray], Any]
    name: str = "model"
    binary: bool = False

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3)`` -> ``(values (H, W, C) float32, valid (H, W) all True)``."""
        d = np.asarray(self.dense_fn(image), np.float32)
        if d.ndim != 3 or d.shape[:2] != np.asarray(image).shape[:2]:
            raise ValueError(
                f"{self.name}: dense_fn must return (H, W, C) for an image of shape "
                f"{np.asarray(image).shape}, got {d.shape}"
            )
        return d, np.ones(d.shape[:2], bool)

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image (H, W, 3)``, ``points (M, 2)`` -> ``(values (M, C) float32, valid (M,))``.

        Bilinear samples of :meth:`dense`, border-clamped like :func:`sand_jax.sample`.
        """
        d, _ = self.dense(image)
        # numpy twin of sand_jax.sample (same clamping): no per-shape compilation per call.
        values = bilinear(d, np.asarray(points, np.float32))
        return values, np.ones(values.shape[0], bool)


class EvalPoints(NamedTuple):
    """The points of one record every method is evaluated on.

    Attributes:
      c1: ``(N, 2)`` valid positives in image 1.
      c2: ``(N, 2)`` their matches in image 2.
      negatives: strategy name -> ``(N, n, 2)`` negatives in image 2 around ``c2``.
    """

    c1: np.ndarray
    c2: np.ndarray
    negatives: dict[str, np.ndarray]


def check_records(records: Sequence[PairRecord]) -> None:
    """Raises ``ValueError`` unless there is at least one record and every record has
    ``matches (N, 4)``, ``valid (N,)`` and ``(H, W, 3)`` images."""
    if len(records) == 0:
        raise ValueError("evaluation needs at least one record")
    for i, r in enumerate(records):
        m = np.asarray(r.matches)
        if m.ndim != 2 or m.shape[1] != 4 or np.asarray(r.valid).shape != (m.shape[0],):
            raise ValueError(
                f"record {i}: matches must be (N, 4) with valid (N,), got {m.shape} and "
                f"{np.asarray(r.valid).shape}"
            )
        if np.asarray(r.image1).ndim != 3 or np.asarray(r.image2).ndim != 3:
            raise ValueError(
                f"record {i}: images must be (H, W, 3), got {np.asarray(r.image1).shape} and "
                f"{np.asarray(r.image2).shape}"
            )


# One compiled program per (N, image size): far cheaper than the miner's op-by-op dispatch.
_mine = jax.jit(mining.mine, static_argnames=("image_hw", "strategies", "n", "proposals"))


def draw_points(
    key: jax.Array,
    records: Sequence[PairRecord],
    *,
    n_negatives: int = 10,
    strategies: Mapping[str, tuple[float, float]] = DEFAULT_STRATEGIES,
) -> list[EvalPoints]:
    """Negatives for every valid positive of every record, from one fixed key.

    Record ``i`` uses ``jax.random.fold_in(key, i)``, split over the strategies by
    :func:`sand_jax.mining.mine`, so the draw does not depend on the methods evaluated.

    Args:
      key: PRNG key (``jax.random.key``).
      records: ``PairRecord`` s; padding rows (``valid`` False) are dropped.
      n_negatives: negatives per positive and strategy.
      strategies: name -> ``(alpha, beta)`` annulus in pixels around the true match.

    Returns:
      One :class:`EvalPoints` per record: ``c1, c2 (N, 2)`` and ``(N, n_negatives, 2)``
      negatives per strategy, ``N`` the record's valid matches.
    """
    check_records(records)
    names = list(strategies)
    out = []
    for i, r in enumerate(records):
        m = np.asarray(r.matches, np.float32)[np.asarray(r.valid, bool)]
        c1, c2 = m[:, :2], m[:, 2:]
        hw = np.asarray(r.image2).shape[:2]
        if c2.shape[0] == 0:
            negs = {n: np.zeros((0, n_negatives, 2), np.float32) for n in names}
        else:
            # Padded to a bucket size (a function of N only) so that records with different
            # numbers of positives share one compiled miner; the padding rows are discarded.
            bucket = max(256, 1 << (c2.shape[0] - 1).bit_length())
            padded = np.zeros((bucket, 2), np.float32)
            padded[: c2.shape[0]] = c2
            drawn = np.asarray(
                _mine(
                    jax.random.fold_in(key, i), padded, tuple(hw),
                    tuple((float(a), float(b)) for a, b in (strategies[n] for n in names)),
                    n=int(n_negatives),
                )
            )[:, : c2.shape[0]]
            negs = {n: drawn[s] for s, n in enumerate(names)}
        out.append(EvalPoints(c1, c2, negs))
    return out
