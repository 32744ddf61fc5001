"""Deterministic, resumable batching with background prefetch.

The batch for step ``s`` is built from the global sample indices ``s * batch_size + b``
(``b < batch_size``) only, through ``source.get(seed, index)``: it is the same whenever it is
built, so a run restarted at ``start_step`` sees exactly the batches it would have seen.

A sample whose read raises :class:`DataError` (a corrupt image or scan met mid-run), or whose
record has fewer than ``min_positives`` valid matches, is replaced by the next candidate of a
deterministic sequence for that slot: candidate 0 is the index itself, candidate ``k >= 1`` is
drawn from ``np.random.default_rng([seed, index, k])`` (random, so a bad pair is not
replaced by its neighbour, which is usually already in the batch). Skips are counted in the
per-batch stats.
"""

from __future__ import annotations

import functools
import queue
import threading
import time
from typing import Any

import numpy as np

from sand_jax.data.record import DataError, PairRecord, PairSource

__all__ = ["Loader", "usable_record"]

_FIELDS = ("image1", "image2", "matches", "valid")


def candidate_index(seed: int, index: int, attempt: int) -> int:
    """The ``attempt``-th candidate for global sample ``index`` (attempt 0 is ``index``)."""
    if attempt == 0:
        return index
    return int(np.random.default_rng([seed, index, attempt]).integers(0, 2**62))


def _sample(
    source: PairSource, seed: int, min_positives: int, max_attempts: int, index: int,
    stats: dict[str, Any],
) -> tuple[int, PairRecord]:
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
    """The record the loader would use for global sample ``index``: candidates are drawn as in
    training until one reads and has ``min_positives`` valid matches. Raises
    :class:`DataError` saying how many candidates failed and why (for checking a source
    before a run writes anything)."""
    stats: dict[str, Any] = {"skipped_corrupt": 0, "skipped_few_positives": 0, "errors": []}
    return _sample(source, seed, min_positives, max_attempts, index, stats)[1]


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


def _build_batch(
    source: PairSource, seed: int, batch_size: int, min_positives: int, max_attempts: int,
    step: int,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    start = time.perf_counter()
    stats: dict[str, Any] = {"skipped_corrupt": 0, "skipped_few_positives": 0, "errors": []}
    indices, records = [], []
    for b in range(batch_size):
        used, record = _sample(source, seed, min_positives, max_attempts, step * batch_size + b, stats)
        indices.append(used)
        records.append(record)
    batch = stack_records(step, indices, records)
    stats["data_seconds"] = time.perf_counter() - start
    return batch, stats


def _work(build, out: queue.Queue, stop: threading.Event, step: int, end: int | None) -> None:
    while not stop.is_set() and (end is None or step < end):
        try:
            item: Any = (step, *build(step))
        except BaseException as e:  # Handed to the consumer, which re-raises it.
            item = e
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                break
            except queue.Full:
                continue
        if isinstance(item, BaseException):
            return
        step += 1


class Loader:
    """Iterates ``(step, batch, stats)`` from ``start_step`` on.

    Args:
      source: any ``PairSource``; its records must have one image size (use fixed crops).
      seed: the run's data seed, passed to ``source.get``.
      batch_size: records per batch.
      start_step: the first step to yield (resume point).
      prefetch: batches prepared ahead in a background thread; 0 builds them in the caller's
        thread (simpler to debug, no overlap).
      min_positives: records with fewer valid matches are skipped (see module docstring).
      num_steps: stop after this many batches (default: never).
      max_attempts: candidates tried per slot before giving up with a :class:`DataError`.

    ``batch`` is a dict of stacked numpy arrays: ``image1``, ``image2`` ``(B, H, W, 3)``
    float32, ``matches (B, N, 4)`` float32, ``valid (B, N)`` bool, ``num_available (B,)``
    int64 and ``index (B,)`` int64 (the source index each row came from). ``stats`` is a dict:
    ``skipped_corrupt``, ``skipped_few_positives`` (counts for this batch), ``errors`` (their
    messages), ``data_seconds`` (time spent preparing this batch) and ``wait_seconds`` (time
    the caller waited for it: near 0 when prefetch hides data preparation).

    Use as an iterator and call :meth:`close` (or use ``with``) to stop the thread early.
    """

    def __init__(
        self,
        source: PairSource,
        *,
        seed: int,
        batch_size: int,
        start_step: int = 0,
        prefetch: int = 2,
        min_positives: int = 1,
        num_steps: int | None = None,
        max_attempts: int = 16,
    ) -> None:
        if batch_size < 1 or start_step < 0 or prefetch < 0 or min_positives < 0:
            raise ValueError(
                "need batch_size >= 1, start_step >= 0, prefetch >= 0 and min_positives >= 0; "
                f"got {batch_size}, {start_step}, {prefetch}, {min_positives}"
            )
        if num_steps is not None and num_steps < 0:
            raise ValueError(f"num_steps must be >= 0; got {num_steps}")
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1; got {max_attempts}")
        self.source = source
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.min_positives = int(min_positives)
        self.max_attempts = int(max_attempts)
        self._next_step = int(start_step)
        self._end = None if num_steps is None else int(start_step) + int(num_steps)
        self._stop = threading.Event()
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if prefetch > 0:
            self._queue = queue.Queue(maxsize=prefetch)
            # The thread gets no reference to self, so dropping the loader stops it (__del__).
            build = functools.partial(
                _build_batch, source, self.seed, self.batch_size, self.min_positives,
                self.max_attempts,
            )
            self._thread = threading.Thread(
                target=_work, args=(build, self._queue, self._stop, self._next_step, self._end),
                name="sand-data", daemon=True,
            )
            self._thread.start()

    def batch(self, step: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Builds the batch of ``step`` synchronously: ``(batch, stats)`` as in the class doc."""
        return _build_batch(
            self.source, self.seed, self.batch_size, self.min_positives, self.max_attempts, step
        )

    # --- iteration ------------------------------------------------------------------------

    def __iter__(self) -> Loader:
        return self

    def __next__(self) -> tuple[int, dict[str, np.ndarray], dict[str, Any]]:
        if self._end is not None and self._next_step >= self._end:
            self.close()
            raise StopIteration
        if self._stop.is_set():
            raise StopIteration
        waited = time.perf_counter()
        if self._queue is None:
            step = self._next_step
            batch, stats = self.batch(step)
        else:
            while True:
                try:
                    item = self._queue.get(timeout=0.1)
                    break
                except queue.Empty:
                    if not self._thread.is_alive() and self._queue.empty():
                        raise RuntimeError("data thread ended without a result") from None
            if isinstance(item, BaseException):
                self.close()
                raise item
            step, batch, stats = item
        stats["wait_seconds"] = time.perf_counter() - waited
        self._next_step = step + 1
        return step, batch, stats

    def close(self) -> None:
        """Stops the background thread (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)

    def __enter__(self) -> Loader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
