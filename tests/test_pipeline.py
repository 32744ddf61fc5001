"""The grain input pipeline: the batches of sand_jax.data.sampling's rule bit for bit (in this process and in worker
processes, for any shard of the batch), an iterator state that resumes exactly, the state in
the checkpoint, and a training run killed with SIGKILL after a checkpoint that resumes with its
data workers to the uninterrupted losses."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from sand_jax import checkpoint
from sand_jax.data.pipeline import IteratorState, PairDataSource, Pipeline
from sand_jax.data.record import DataError
from tests.test_sampling import FakeSource, reference_batch
from tests.test_train import TINY  # its compiled step is this module's too
from train.config import TrainConfig, resolve
from train.trainer import train_and_evaluate

ROOT = Path(__file__).resolve().parents[1]
# The corrupt and few-positive indices make the skip-and-count path part of every comparison.
BAD = dict(corrupt={1, 7}, few={4})
KW = dict(seed=3, batch_size=3, min_positives=2)


def batches(it):
    with it:
        return [(step, batch, stats) for step, batch, stats in it]


def assert_same(got, want):
    assert [s for s, _, _ in got] == [s for s, _, _ in want]
    for (_, a, sa), (_, b, sb) in zip(got, want):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        for k in ("skipped_corrupt", "skipped_few_positives", "errors"):
            assert sa[k] == sb[k], k


@pytest.fixture(scope="module")
def reference_batches():
    """The six first batches by the sampling rule (no pipeline involved)."""
    src = FakeSource(**BAD)
    return [(step, *reference_batch(src, KW["seed"], step, KW["batch_size"], KW["min_positives"]))
            for step in range(6)]


@pytest.mark.parametrize("prefetch", [0, 2])
def test_in_process_pipeline_gives_the_reference_batches_and_skips(reference_batches, prefetch):
    got = batches(Pipeline(FakeSource(**BAD), **KW, stop=6, prefetch=prefetch))
    assert_same(got, reference_batches)
    assert sum(s["skipped_corrupt"] for _, _, s in got) == 2
    assert sum(s["skipped_few_positives"] for _, _, s in got) == 1
    assert all(s["wait_seconds"] >= 0 and s["data_seconds"] >= 0 for _, _, s in got)


def test_a_process_shard_is_its_rows_of_the_global_batch(reference_batches):
    for rows in ((0, 1), (1, 3)):
        got = batches(Pipeline(FakeSource(**BAD), **KW, stop=6, rows=rows))
        for (_, part, _), (_, whole, _) in zip(got, reference_batches):
            for k in whole:
                np.testing.assert_array_equal(part[k], whole[k][slice(*rows)], err_msg=k)


def test_the_random_access_source_is_the_sampling_rule():
    records = PairDataSource(FakeSource(**BAD), seed=3, min_positives=2)
    used, record, stats = records[7]  # corrupt: replaced by its first candidate
    assert used != 7 and stats["skipped_corrupt"] == 1 and "corrupt image for index 7" in stats["errors"][0]
    assert record.image1[0, 0, 0] == 3000 + used
    assert len(records) >= 2**62


def test_the_iterator_state_resumes_exactly_and_is_json(reference_batches):
    first = Pipeline(FakeSource(**BAD), **KW, stop=2, end=6)
    head = batches(first)
    state = json.loads(json.dumps(first.get_state()))
    assert state["next_step"] == 2
    rest = batches(Pipeline(FakeSource(**BAD), **KW, stop=6, end=6, state=state))
    assert_same(head + rest, reference_batches)


def test_a_state_of_another_layout_is_refused():
    p = Pipeline(FakeSource(), seed=0, batch_size=2, stop=1, end=4)
    batches(p)
    with pytest.raises(ValueError, match="iterator state is of a pipeline with .*'workers': 0"):
        Pipeline(FakeSource(), seed=0, batch_size=2, end=4, workers=1, state=p.get_state())
    with pytest.raises(ValueError, match="rows must be"):
        Pipeline(FakeSource(), seed=0, batch_size=2, rows=(1, 3))


def test_no_usable_record_is_a_data_error_naming_the_sample():
    candidates = {int(np.random.default_rng([0, 0, k]).integers(0, 2**62)) for k in range(1, 16)}
    p = Pipeline(FakeSource(corrupt={0} | candidates), seed=0, batch_size=1, stop=2)
    with pytest.raises(DataError, match="no usable record for sample 0 after 16 candidates"):
        next(p)
    p.close()


def test_two_worker_processes_give_the_same_batches_and_resume_from_their_state(reference_batches):
    first = Pipeline(FakeSource(**BAD), **KW, stop=3, end=6, workers=2)
    head = batches(first)
    state = json.loads(json.dumps(first.get_state()))
    resumed = Pipeline(FakeSource(**BAD), **KW, stop=6, end=6, workers=2, state=state)
    rest = batches(resumed)
    assert_same(head + rest, reference_batches)
    # Prepared in two worker processes, neither of them this one.
    for part in (head, rest):
        pids = {s["worker_pid"] for _, _, s in part}
        assert len(pids) == 2 and os.getpid() not in pids


class DyingSource(FakeSource):
    """Dies (as if killed for memory) in a worker process when it reaches index 3."""

    def __init__(self):
        super().__init__()
        self.parent = os.getpid()

    def get(self, seed, index):
        if index == 3 and os.getpid() != self.parent:
            os._exit(9)
        return super().get(seed, index)


def test_a_dead_worker_stops_the_pipeline_with_an_error():
    with Pipeline(DyingSource(), seed=0, batch_size=1, stop=8, workers=1) as p:
        with pytest.raises(RuntimeError, match="Worker process was terminated unexpectedly with exit code 9"):
            for _ in p:
                pass


def test_the_iterator_state_is_saved_and_read_with_the_checkpoint(tmp_path):
    import jax.numpy as jnp

    variables = {"params": {"final": {"kernel": jnp.ones((1, 1, 4, 2))}}, "batch_stats": {}}
    state = {"variables": variables}
    stored = checkpoint.checkpoint_config({}, variables)
    mngr = checkpoint.manager(tmp_path)
    data = {"next_step": 3, "grain": {"next_index": 3}}
    checkpoint.write_step(mngr, 3, state, stored, data)
    checkpoint.write_step(mngr, 4, state, stored)  # without one (as sand_jax.checkpoint.save)
    assert checkpoint.read_data_state(mngr, 3) == data
    assert checkpoint.read_data_state(mngr, 4) is None
    (tmp_path / "checkpoints" / "3" / "data" / "process_0-of-1.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="3: cannot restore the data iterator state"):
        checkpoint.read_data_state(mngr, 3)
    mngr.close()
    assert IteratorState({"a": 1}).get_state() == b'{"a": 1}'



def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")  # a zombie has exited


def losses_of(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_run_killed_after_a_checkpoint_resumes_its_workers_exactly(tmp_path):
    """In a subprocess: an uninterrupted run preparing its pairs in that process, then the same
    run with two data workers, SIGKILLed right after step 2's checkpoint (workers alive). Here:
    the killed run resumed (its workers restarted from the saved iterator state) ends with the
    uninterrupted losses. (TINY is test_train's config: in a whole-suite run this process
    reuses that module's compiled step.)"""
    run, straight = tmp_path / "killed", tmp_path / "straight"
    script = textwrap.dedent(
        f"""
        import os, signal
        from sand_jax import checkpoint
        from train.config import TrainConfig, resolve
        from train.trainer import train_and_evaluate

        def write_then_die(mngr, step, *args, write=checkpoint.write_step):
            write(mngr, step, *args)
            if step == 2:
                os.kill(os.getpid(), signal.SIGKILL)

        if __name__ == "__main__":  # the data workers import this file too
            train_and_evaluate(resolve(TrainConfig(**{TINY!r})), {str(straight)!r}, log=lambda s: None)
            checkpoint.write_step = write_then_die
            train_and_evaluate(resolve(TrainConfig(**{TINY!r}, data_workers=2)), {str(run)!r},
                               log=lambda s: None)
        """
    )
    path = tmp_path / "die.py"
    path.write_text(script)
    proc = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["2"]
    saved = json.loads((run / "checkpoints" / "2" / "data" / "process_0-of-1.json").read_text())
    assert saved["next_step"] == 2 and saved["workers"] == 2
    assert len(losses_of(run)) == 2
    messages = []
    config = resolve(TrainConfig(**TINY, data_workers=2))
    assert train_and_evaluate(config, run, log=messages.append)["step"] == 4
    assert any("resumed" in m and "from step 2" in m for m in messages), messages
    np.testing.assert_allclose(losses_of(run), losses_of(straight), rtol=1e-6)
    assert len(losses_of(straight)) == 4


def test_workers_exit_when_the_training_process_is_killed(tmp_path):
    """A process reading an endless pipeline is SIGKILLed with its worker busy: the worker,
    orphaned, exits by itself (grain's would wait on its full queue forever)."""
    script = textwrap.dedent(
        """
        import os, signal, sys
        from sand_jax.data.pipeline import Pipeline
        from tests.test_sampling import FakeSource, reference_batch

        if __name__ == "__main__":
            p = Pipeline(FakeSource(), seed=0, batch_size=1, workers=1)
            next(p)
            tasks = f"/proc/{os.getpid()}/task"  # the children of every thread
            print(" ".join(c for t in os.listdir(tasks) for c in open(f"{tasks}/{t}/children").read().split()))
            sys.stdout.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    path = tmp_path / "orphan.py"
    path.write_text(script)
    proc = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    children = [int(pid) for pid in proc.stdout.split()]
    assert children  # the worker (and multiprocessing's resource tracker)
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(pid) for pid in children)
