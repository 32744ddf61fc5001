"""The one training/evaluation record every correspondence source produces.

A record is an image pair with sparse ground-truth correspondences, padded to a fixed count so
that batches of records have static shapes under ``jax.jit``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np


class PairRecord(NamedTuple):
    """Two images and their correspondences.

    Attributes:
      image1: ``(H, W, 3)`` float32 in [0, 1].
      image2: ``(H, W, 3)`` float32 in [0, 1], same size as ``image1``.
      matches: ``(N, 4)`` float32 rows ``(x1, y1, x2, y2)``: sub-pixel points, x right, y down,
        pixel centres at integers. Rows where ``valid`` is False are padding (zeros).
      valid: ``(N,)`` bool.
      num_available: how many correspondences the source had before capping to ``N``.
    """

    image1: np.ndarray
    image2: np.ndarray
    matches: np.ndarray
    valid: np.ndarray
    num_available: int


class PairSource(Protocol):
    """A deterministic, lazy source of records.

    ``get(seed, index)`` must depend only on its arguments (and the source's configuration), so
    that training can resume exactly: the record for global sample ``index`` of a run with
    ``seed`` is the same whenever it is asked for.
    """

    def __len__(self) -> int:
        """The number of distinct underlying pairs (indices wrap around modulo this)."""
        ...

    def get(self, seed: int, index: int) -> PairRecord:
        ...


def pad_matches(
    rng: np.random.Generator, matches: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """Caps ``matches (M, 4)`` to a random subset of at most ``n`` rows and pads to ``n``.

    Returns ``(matches (n, 4) float32, valid (n,) bool, M)``.
    """
    matches = np.asarray(matches, dtype=np.float32).reshape(-1, 4)
    available = matches.shape[0]
    if available > n:
        matches = matches[np.sort(rng.choice(available, size=n, replace=False))]
    out = np.zeros((n, 4), np.float32)
    valid = np.zeros((n,), bool)
    out[: matches.shape[0]] = matches
    valid[: matches.shape[0]] = True
    return out, valid, available
