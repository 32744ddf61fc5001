"""Data-parallel training: two CPU devices give the trajectory of one (the same global batch).

Its own file (a fresh process that compiles the step twice, the suite's longest test), so that
pytest-xdist's file-wise scheduling can run it beside test_train.py instead of after it.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import chex

ROOT = Path(__file__).resolve().parents[1]


def test_two_devices_give_the_same_trajectory_as_one():
    # A fresh process: set_n_cpu_devices must run before JAX starts its CPU backend (here it
    # raises RuntimeError once any JAX operation has run, as in this pytest process).
    script = textwrap.dedent(
        """
        import chex
        chex.set_n_cpu_devices(2)  # sets XLA_FLAGS before the first JAX operation
        import json, sys, tempfile
        from train.config import TrainConfig, resolve
        from train.trainer import train_and_evaluate
        import jax
        assert jax.device_count() == 2, jax.devices()
        out = {}
        for devices in (1, 2):
            cfg = resolve(TrainConfig(data="photos", crop_hw=(32, 32), positives=32, min_positives=8,
                                      negatives=2, steps=2, batch_size=2, devices=devices,
                                      log_every=1, checkpoint_every=2, eval_points=0))
            with tempfile.TemporaryDirectory() as d:
                train_and_evaluate(cfg, d + "/run", log=lambda s: None)
                out[devices] = [json.loads(l)["loss"]
                                for l in open(d + "/run/metrics.jsonl").read().splitlines()]
        print(json.dumps(out))
        """
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    # Same parameters, same global batch: the first step agrees to float rounding (the BN and
    # loss reductions are summed in another order across devices).
    chex.assert_trees_all_close(out["2"][0], out["1"][0], rtol=1e-5)
    # Adam divides by sqrt(v) + 1e-8, which turns that rounding in near-zero gradients into
    # lr-sized updates of different sign, so the next step agrees to a looser tolerance.
    chex.assert_trees_all_close(out["2"][1], out["1"][1], rtol=5e-3)
