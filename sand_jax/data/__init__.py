"""Correspondence sources: every source yields the same :class:`PairRecord`."""

from sand_jax.data.record import PairRecord, PairSource, pad_matches

__all__ = ["PairRecord", "PairSource", "pad_matches"]
