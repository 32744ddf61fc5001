"""The training input pipeline on ``grain``: worker processes, per-process shards, and an
iterator state that goes into every checkpoint.

The batch of step ``s`` is made of the usable records of global sample indices
``s * batch_size + b``, each found by the deterministic candidate sequence of
:mod:`sand_jax.data.sampling` (:func:`~sand_jax.data.sampling.sample_record`), so a pair
depends only on ``(seed, index)`` — whether it is prepared in this process or in a worker, and
however many workers there are.

- :class:`PairDataSource` is any ``PairSource`` as a grain random-access source: item ``i`` is
  ``(index used, record, skip stats)`` of global sample ``i``.
- :class:`Pipeline` iterates ``(step, batch, stats)``, from the rows
  ``rows = (lo, hi)`` of the global batch only (a process's shard: each host prepares just
  the pairs its devices hold), prepared by ``workers`` grain worker processes (0: a
  background thread of this process). :meth:`Pipeline.get_state` is the
  iterator state (grain's, plus the first step of the range it was built on), and a Pipeline
  built with ``state=`` continues exactly where that state was taken.
- :class:`IteratorState` carries such a state through grain's Orbax checkpoint handler
  (``grain.checkpoint.CheckpointSave`` / ``CheckpointRestore``), which writes one file per
  process.

Worker processes are started with ``spawn`` (grain's choice: a forked copy of a process running
JAX threads could deadlock) and restricted to JAX's CPU backend before they prepare anything,
so that on a GPU host no worker claims accelerator memory; a worker exits when the training
process is gone (also after ``kill -9``).
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

import grain
import numpy as np

from sand_jax.data.sampling import new_stats, sample_record, stack_records
from sand_jax.data.record import PairSource

__all__ = ["INDEX_LIMIT", "IteratorState", "PairDataSource", "Pipeline"]

# Global sample indices (and replacement candidates, < 2**62) are below this.
INDEX_LIMIT = 2**62
_NO_SHARED_MEMORY = 2**62  # min_shm_size: no array is that large


class PairDataSource:
    """A ``PairSource`` as a grain ``RandomAccessDataSource``.

    ``self[i]`` is ``(used, record, stats)``: the record training uses for global sample
    ``i`` (``used`` is the source index it came from: ``i``, or a replacement candidate when
    ``i`` was unreadable or had fewer than ``min_positives`` valid matches) and the skip
    counts of that search (``skipped_corrupt``, ``skipped_few_positives``, ``errors``).
    Raises :class:`~sand_jax.data.record.DataError` when no candidate is usable.
    """

    def __init__(self, source: PairSource, *, seed: int, min_positives: int = 1, max_attempts: int = 16):
        if min_positives < 0 or max_attempts < 1:
            raise ValueError(
                f"need min_positives >= 0 and max_attempts >= 1; got {min_positives}, {max_attempts}"
            )
        self.source = source
        self.seed = int(seed)
        self.min_positives = int(min_positives)
        self.max_attempts = int(max_attempts)

    def __len__(self) -> int:
        return INDEX_LIMIT

    def __getitem__(self, index: int):
        stats = new_stats()
        used, record = sample_record(self.source, self.seed, int(index), stats,
                                     min_positives=self.min_positives, max_attempts=self.max_attempts)
        return used, record, stats

    def __repr__(self) -> str:
        return f"PairDataSource({type(self.source).__name__}, seed={self.seed})"


class _StepBatch:
    """``step -> (step, batch, stats)``: rows ``lo..hi-1`` of the global batch of ``step``."""

    def __init__(self, records: PairDataSource, batch_size: int, rows: tuple[int, int]):
        self.records, self.batch_size, self.rows = records, batch_size, rows

    def __call__(self, step: int):
        step = int(step)
        start = time.perf_counter()
        stats = new_stats()
        indices, records = [], []
        for b in range(*self.rows):
            used, record, found = self.records[step * self.batch_size + b]
            for k in ("skipped_corrupt", "skipped_few_positives"):
                stats[k] += found[k]
            stats["errors"] += found["errors"]
            indices.append(used)
            records.append(record)
        batch = stack_records(step, indices, records)
        stats["data_seconds"] = time.perf_counter() - start
        stats["worker_pid"] = os.getpid()
        return step, batch, stats


def _watch_parent(parent: int, interval: float = 0.5) -> None:
    while os.getppid() == parent:
        time.sleep(interval)
    os._exit(1)  # the training process is gone (killed): nothing will read this worker's batches


def _init_worker(worker_index: int, worker_count: int) -> None:
    """Runs first in every worker process: JAX (if a source uses it) stays on the CPU, and the
    worker exits when the training process dies, even by SIGKILL (grain's workers would
    otherwise wait forever on a full queue)."""
    os.environ["JAX_PLATFORMS"] = "cpu"
    try:
        import jax

        jax.config.update("jax_platforms", "cpu")
    except Exception:  # no JAX, or its backend already chosen: nothing to restrict
        pass
    threading.Thread(target=_watch_parent, args=(os.getppid(),), name="sand-parent-watch", daemon=True).start()


class IteratorState:
    """A :meth:`Pipeline.get_state` value as grain's checkpoint handler stores it (JSON, one
    file per process): ``grain.checkpoint.CheckpointSave(IteratorState(state))`` to save,
    ``CheckpointRestore(IteratorState())`` to read it back into ``.value``."""

    def __init__(self, value: dict[str, Any] | None = None):
        self.value = value

    def get_state(self) -> bytes:
        return json.dumps(self.value, sort_keys=True).encode()

    def set_state(self, state: bytes) -> None:
        self.value = json.loads(state)

    def start_prefetch(self) -> None:  # called by grain's handler after a restore
        pass


class Pipeline:
    """Iterates ``(step, batch, stats)`` for the steps ``start_step .. stop - 1``.

    Args:
      source: any ``PairSource`` (one image size: fixed crops).
      seed: the run's data seed.
      batch_size: records per global batch.
      start_step: the first step (ignored when ``state`` is given: the state says where).
      stop: the step to stop before (default: never).
      rows: ``(lo, hi)``, the rows of the global batch this process prepares (default all).
      workers: grain worker processes (0: prepare in this process, in a background thread
        when ``prefetch`` > 0).
      prefetch: batches prepared ahead (per worker when ``workers`` > 0).
      min_positives: records with fewer valid matches are skipped (:mod:`sand_jax.data.sampling`).
      max_attempts: candidates tried per slot before giving up with a ``DataError``.
      state: a :meth:`get_state` value to continue from (a checkpoint's).
      end: the last step + 1 of the range the pipeline is built on; a ``state`` is only
        valid for a pipeline of the same range, workers and rows (the trainer passes
        ``config.steps``).

    ``batch`` is a dict of stacked numpy arrays (rows ``lo..hi-1`` only): ``image1``,
    ``image2`` ``(B, H, W, 3)`` float32, ``matches (B, N, 4)`` float32, ``valid (B, N)``
    bool, ``num_available (B,)`` int64 and ``index (B,)`` int64 (the source index each row
    came from). ``stats``: ``skipped_corrupt``, ``skipped_few_positives`` (this batch's
    counts), ``errors`` (their messages), ``data_seconds`` (measured where the batch was
    prepared, in its worker), ``worker_pid`` and ``wait_seconds`` (how long the caller waited).
    """

    def __init__(
        self,
        source: PairSource,
        *,
        seed: int,
        batch_size: int,
        start_step: int = 0,
        stop: int | None = None,
        rows: tuple[int, int] | None = None,
        workers: int = 0,
        prefetch: int = 2,
        min_positives: int = 1,
        max_attempts: int = 16,
        state: dict[str, Any] | None = None,
        end: int | None = None,
    ) -> None:
        rows = (0, batch_size) if rows is None else (int(rows[0]), int(rows[1]))
        if batch_size < 1 or start_step < 0 or prefetch < 0 or workers < 0:
            raise ValueError(
                "need batch_size >= 1, start_step >= 0, prefetch >= 0 and workers >= 0; "
                f"got {batch_size}, {start_step}, {prefetch}, {workers}"
            )
        if not 0 <= rows[0] < rows[1] <= batch_size:
            raise ValueError(f"rows must be (lo, hi) with 0 <= lo < hi <= batch_size {batch_size}; got {rows}")
        end = INDEX_LIMIT // batch_size if end is None else int(end)
        self.layout = {"workers": int(workers), "rows": list(rows), "batch_size": int(batch_size), "end": end}
        if state is not None:
            saved = {k: state.get(k) for k in self.layout}
            if saved != self.layout:
                raise ValueError(
                    f"the iterator state is of a pipeline with {saved}, this one has {self.layout}"
                )
            first = int(state["first_step"])
        else:
            first = int(start_step)
        self.first_step = first
        self.records = PairDataSource(source, seed=seed, min_positives=min_positives, max_attempts=max_attempts)
        steps = grain.MapDataset.range(first, max(end, first)).map(_StepBatch(self.records, batch_size, rows))
        if workers == 0:
            ds = steps.to_iter_dataset(
                grain.ReadOptions(num_threads=1 if prefetch else 0, prefetch_buffer_size=prefetch)
            )
        else:
            ds = steps.to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
            # Batches travel pickled through the workers' queues, not in shared memory: grain
            # leaks the shared-memory blocks of batches still buffered when it is closed.
            ds = grain.experimental.WithOptionsIterDataset(
                ds, grain.experimental.DatasetOptions(min_shm_size=_NO_SHARED_MEMORY)
            )
            ds = ds.mp_prefetch(
                grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=max(prefetch, 1)),
                worker_init_fn=_init_worker,
            )
        self._iterator = iter(ds)
        if state is not None:
            self._iterator.set_state(state["grain"])
        self._stop = stop
        self._next_step = first if state is None else int(state["next_step"])
        self._closed = False

    def get_state(self) -> dict[str, Any]:
        """The iterator state after the last yielded batch: JSON-serialisable."""
        return {
            **self.layout,
            "first_step": self.first_step,
            "next_step": self._next_step,
            "grain": self._iterator.get_state(),
        }

    def __iter__(self) -> Pipeline:
        return self

    def __next__(self) -> tuple[int, dict[str, np.ndarray], dict[str, Any]]:
        if self._closed or (self._stop is not None and self._next_step >= self._stop):
            self.close()
            raise StopIteration
        waited = time.perf_counter()
        try:
            step, batch, stats = next(self._iterator)
        except StopIteration:
            self.close()
            raise
        stats = dict(stats)
        stats["wait_seconds"] = time.perf_counter() - waited
        if step != self._next_step:
            self.close()
            raise RuntimeError(
                f"the data pipeline yielded step {step} where step {self._next_step} was due "
                "(a restored iterator state that does not match its pipeline)"
            )
        self._next_step = step + 1
        return step, batch, stats

    def close(self) -> None:
        """Stops the worker processes and threads (idempotent)."""
        if self._closed:
            return
        self._closed = True
        close = getattr(self._iterator, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
