"""Multi-process training on one machine: two processes with one CPU device each, joined by
``--distributed true --coordinator-address HOST:PORT --num-processes 2 --process-id I`` (gloo
collectives), train as one process with two devices does; process 0 alone writes the logs,
every process writes its data iterator state and restores the checkpoint."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FLAGS = ["--data", "photos", "--crop-hw", "32,32", "--positives", "32", "--min-positives", "8",
         "--negatives", "2", "--steps", "2", "--batch-size", "2", "--log-every", "1",
         "--checkpoint-every", "1", "--eval-points", "0", "--warmup-steps", "1"]

# train.main's entry point, called twice in one process: first stopped after step 1 (as if
# interrupted), then again: the rerun resumes from step 1's checkpoint. One process, one compile.
SCRIPT = textwrap.dedent(
    """
    import sys
    import train.trainer
    from train import main

    if __name__ == "__main__":  # the data workers import this file too
        train_and_evaluate = train.trainer.train_and_evaluate
        train.trainer.train_and_evaluate = lambda c, w: train_and_evaluate(c, w, stop_after=1)
        assert main.main(sys.argv[1:]) == 0
        train.trainer.train_and_evaluate = train_and_evaluate
        assert main.main(sys.argv[1:]) == 0
    """
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(script: Path, argv: list[str], devices: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    return subprocess.Popen([sys.executable, str(script), *argv], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(procs: list[subprocess.Popen]) -> list[str]:
    """Every process's stderr, once all have ended (a failure shows all of them)."""
    errs = []
    for proc in procs:
        try:
            errs.append(proc.communicate(timeout=1800)[1])  # minutes on a loaded 2-core machine
        except subprocess.TimeoutExpired:
            proc.kill()
            errs.append(proc.communicate()[1])
    report = "\n".join(f"--- process {i}, exit {p.returncode}:\n{e[-2500:]}" for i, (p, e) in enumerate(zip(procs, errs)))
    assert all(p.returncode == 0 for p in procs), report
    return errs


def logged(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_two_processes_train_as_two_devices_and_both_restore(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    two_procs, one_proc = tmp_path / "two_processes", tmp_path / "one_process"
    address = f"127.0.0.1:{free_port()}"
    procs = [
        start(script, [*FLAGS, "--workdir", str(two_procs), "--data-workers", "1", "--distributed", "true",
                       "--coordinator-address", address, "--num-processes", "2", "--process-id", str(i)],
              devices=1)
        for i in (0, 1)
    ]
    reference = start(script, [*FLAGS, "--workdir", str(one_proc)], devices=2)
    *errs, _ = finish([*procs, reference])

    # Each process restored step 1 (its own data iterator state: one file per process).
    for i, err in enumerate(errs):
        prefix = "" if i == 0 else f"[process {i}] "
        assert f"{prefix}resumed {two_procs} from step 1" in err, err[-3000:]
    assert "1 device(s) of 2 processes" not in errs[0] and "2 device(s) of 2 processes" in errs[0]
    data = two_procs / "checkpoints" / "2" / "data"
    files = sorted(p.name for p in data.iterdir() if p.name.startswith("process_"))
    assert files == ["process_0-of-2.json", "process_1-of-2.json"]
    rows = [json.loads((data / f"process_{i}-of-2.json").read_text())["rows"] for i in (0, 1)]
    assert rows == [[0, 1], [1, 2]]  # each process prepared its own pair of the batch

    # Process 0 alone wrote the logs: one line per step (the rerun trimmed and rewrote step 2).
    two, one = logged(two_procs), logged(one_proc)
    assert [m["step"] for m in two] == [m["step"] for m in one] == [1, 2]
    # The same global batch and parameters: the first step to float rounding (reductions in
    # another order), the second looser (Adam turns that rounding in near-zero gradients into
    # lr-sized updates; see test_train's two-device test).
    np.testing.assert_allclose(two[0]["loss"], one[0]["loss"], rtol=1e-5)
    np.testing.assert_allclose(two[1]["loss"], one[1]["loss"], rtol=5e-3)
    assert json.loads((two_procs / "config.json").read_text())["num_processes"] == 2
