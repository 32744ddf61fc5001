"""Named negative-mining strategies and the paper's model variants.

A strategy is an annulus (alpha, beta) in pixels around the true match from which negatives
are drawn (paper eq. 7): G = (0, inf) gives globally unique descriptors, L = (0, 25) locally
discriminative ones, I = (0, 75) is in between. A hierarchical variant splits the descriptor
channels into one group per strategy (paper section 3.3).
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Strategy:
    """Negatives are drawn with ``alpha < ||c2' - c2|| < beta`` (pixels; ``beta=inf``: anywhere)."""

    name: str
    alpha: float
    beta: float

    def __post_init__(self):
        if not (self.alpha >= 0 and self.beta > self.alpha):
            raise ValueError(
                f"strategy {self.name!r} needs 0 <= alpha < beta; got alpha={self.alpha}, beta={self.beta}"
            )


G = Strategy("G", 0.0, math.inf)
I = Strategy("I", 0.0, 75.0)  # noqa: E741 - the paper's name for the intermediate strategy
L = Strategy("L", 0.0, 25.0)
STRATEGIES: dict[str, Strategy] = {s.name: s for s in (G, I, L)}

PAPER_MARGIN = 0.5
PAPER_NEGATIVES = 10


def split_channels(n_dims: int, n_groups: int) -> tuple[int, ...]:
    """Splits ``n_dims`` channels into ``n_groups`` as evenly as possible, larger groups first.

    32 channels in 3 groups: (11, 11, 10).
    """
    if n_groups < 1 or n_groups > n_dims:
        raise ValueError(f"cannot split {n_dims} channels into {n_groups} groups")
    base, extra = divmod(n_dims, n_groups)
    return tuple(base + (1 if i < extra else 0) for i in range(n_groups))


@dataclasses.dataclass(frozen=True)
class Preset:
    """A model variant of the paper: descriptor size, one strategy and margin per channel group."""

    name: str
    n_dims: int
    strategies: tuple[Strategy, ...]
    margins: tuple[float, ...]

    @property
    def group_sizes(self) -> tuple[int, ...]:
        return split_channels(self.n_dims, len(self.strategies))


def _variant(dims: int, mining: str) -> Preset:
    strategies = tuple(STRATEGIES[c] for c in mining)
    # The paper's 3D hierarchical model has 3 channels per group ("GL (6D)" in table 1).
    n_dims = dims * len(strategies) if dims == 3 else dims
    return Preset(f"{dims}D-{mining}", n_dims, strategies, (PAPER_MARGIN,) * len(strategies))


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [_variant(d, m) for d in (3, 10, 32) for m in ("G", "L", "GL")]
    + [_variant(32, "I"), _variant(32, "GIL")]
}


def preset(name: str) -> Preset:
    """The preset called ``name`` (e.g. ``'32D-GL'``); a ``ValueError`` lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
