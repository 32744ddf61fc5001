"""Which record a training batch takes for each of its slots, deterministically.

The batch for step ``s`` is built from the global sample indices ``s * batch_size + b``
(``b < batch_size``) only, through ``source.get(seed, index)``: it is the same whenever and
wherever it is built (:class:`sand_jax.data.pipeline.Pipeline`, in this process or in its
workers), so a run restarted at any step sees exactly the batches it would have seen.

A sample whose read raises :class:`DataError` (a corrupt image or scan met mid-run), or whose
record has fewer than ``min_positives`` valid matches, is replaced by the next candidate of a
deterministic sequence for that slot: candidate 0 is the index itself, candidate ``k >= 1`` is
drawn from ``np.random.default_rng([seed, index, k])`` (random, so a bad pair is not
replaced by its neighbour, which is usually already in the batch). Skips are counted in the
per-batch stats.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sand_jax.data.record import DataError, PairRecord, PairSource

__all__ = ["candidate_index", "check_batch_shapes", "new_stats", "sample_record", "stack_records", "usable_record"]

_FIELDS = ("image1", "image2", "matches", "valid")


def candidate_index(seed: int, index: int, attempt: int) -> int:
    """The ``attempt``-th candidate for global sample ``index`` (attempt 0 is ``index``)."""
    if attempt == 0:
        return index
    return int(np.random.default_rng([seed, index, attempt]).integers(0, 2**62))


def new_stats() -> dict[str, Any]:
    """Empty skip counts, as :func:`sample_record` updates them."""
    return {"skipped_corrupt": 0, "skipped_few_positives": 0, "errors": []}


def sample_record(
    source: PairSource, seed: int, index: int, stats: dict[str, Any], *, min_positives: int,
    max_attempts: int,
) -> tuple[int, PairRecord]:
    """``(index used, record)`` for global sample ``index``: the first of its candidates
    (:func:`candidate_index`) that reads and has ``min_positives`` valid matches, each skip
    counted in ``stats`` (:func:`new_stats`; the messages of unreadable ones in
    ``stats['errors']``). Raises :class:`DataError` after ``max_attempts`` candidates, saying
    how many failed and why."""
    corrupt_before = stats["skipped_corrupt"]
    for attempt in range(max_attempts):
        candidate = candidate_index(seed, index, attempt)
        try:
            record = source.get(seed, candidate)
        except DataError as e:
            stats["skipped_corrupt"] += 1
            stats["errors"].append(f"index {candidate}: {e}")
            continue
        if int(np.count_nonzero(record.valid)) < min_positives:
            stats["skipped_few_positives"] += 1
            continue
        return candidate, record
    unreadable = stats["skipped_corrupt"] - corrupt_before
    few = max_attempts - unreadable
    why = [f"{unreadable} could not be read" + (f" (last: {stats['errors'][-1]})" if unreadable else "")]
    if few:
        why.append(f"{few} had fewer than min_positives={min_positives} valid matches")
    raise DataError(f"no usable record for sample {index} after {max_attempts} candidates: {'; '.join(why)}")


def usable_record(
    source: PairSource, seed: int, index: int, *, min_positives: int, max_attempts: int = 16
) -> PairRecord:
    """The record training uses for global sample ``index`` (:func:`sample_record`, for
    checking a source before a run writes anything)."""
    return sample_record(source, seed, index, new_stats(), min_positives=min_positives,
                         max_attempts=max_attempts)[1]


def check_batch_shapes(step: int, indices: list[int], records: list[PairRecord]) -> None:
    """Raises :class:`DataError` when the records of one batch differ in an array's shape."""
    for name in _FIELDS:
        shapes = {np.shape(getattr(r, name)) for r in records}
        if len(shapes) > 1:
            raise DataError(
                f"step {step}: records of indices {indices} differ in {name} shape "
                f"{sorted(shapes)}; give the source a fixed crop size"
            )


def stack_records(step: int, indices: list[int], records: list[PairRecord]) -> dict[str, np.ndarray]:
    """The batch of ``step``: each record field stacked, with ``num_available`` and the sample
    ``index`` of every row (:func:`check_batch_shapes` first)."""
    check_batch_shapes(step, indices, records)
    batch = {name: np.stack([getattr(r, name) for r in records]) for name in _FIELDS}
    batch["num_available"] = np.array([r.num_available for r in records], np.int64)
    batch["index"] = np.array(indices, np.int64)
    return batch
