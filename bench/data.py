"""Data-loading benchmark: what a pair costs, pairs/s against data workers, and whether the
training step waits for its batch.

``python -m bench.data [--data scenes] [--crops 160x160,256x512] [--workers 0,1,2] [--steps 6]
[--step-seconds 0.03]``

For each crop, on the training source ``--data`` names (built as ``train.main`` builds it):

1. **one pair**: the time to prepare one pair in this process (``PairDataSource``, the median
   of ``--pairs`` pairs after one warm-up pair);
2. **pairs/s, data only**: the grain ``Pipeline`` with each ``--workers`` count, nothing else
   running (the first batch, which pays for starting the workers, is left out and reported
   as ``start s``); ``serial`` is the baseline: the pipeline without prefetch, each batch
   built in the consumer's thread when it is asked for;
3. **in front of the real jitted step**: the same pipelines feeding ``--steps`` training steps;
   per setting the mean time the step loop waited for its batch, the step time, and the wait
   as a share of the step (the first step, which compiles, is left out);
1b. with ``--cache DIR``: the same pairs through the disk cache (``train.main --data-cache``),
   CPU seconds per pair when they are rendered and written (cold) and when read back (warm);
4. **workers to feed a step**: ``ceil(pair time * batch / step time)`` for the measured step
   and for ``--step-seconds`` (a GPU step), assuming each worker has a core of its own.

Everything is measured in one invocation, so the ratios hold under the machine's load, which
is printed (``os.getloadavg``) before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import jax
import numpy as np

from sand_jax.data.pipeline import PairDataSource, Pipeline
from train import step as step_lib
from train.config import TrainConfig, resolve
from train.data import build_training_source


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def _make(kind, source, config, steps):
    common = dict(seed=config.seed, batch_size=config.batch_size, min_positives=config.min_positives)
    if kind == "serial":
        return Pipeline(source, **common, stop=steps, workers=0, prefetch=0)
    return Pipeline(source, **common, stop=steps, workers=int(kind))


def pair_seconds(source, config, n: int) -> float:
    records = PairDataSource(source, seed=config.seed, min_positives=config.min_positives)
    records[10_000]  # warm-up (caches, lazy imports)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        records[i]
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def cache_cpu_seconds(config, folder: str, n: int) -> tuple[float, float, float]:
    """CPU seconds per pair of the first ``n`` pairs: uncached, through an empty disk cache
    (rendered and written), and read back from it."""
    import tempfile

    def cpu_per_pair(source) -> float:
        records = PairDataSource(source, seed=config.seed, min_positives=config.min_positives)
        t0 = time.process_time()
        for i in range(n):
            records[i]
        return (time.process_time() - t0) / n

    plain = cpu_per_pair(build_training_source(config))
    root = tempfile.mkdtemp(dir=folder)  # empty: every pair is a miss once
    cold = cpu_per_pair(build_training_source(config, cache=root))
    warm = cpu_per_pair(build_training_source(config, cache=root))
    return plain, cold, warm


def data_only(kind, source, config, steps: int) -> tuple[float, float]:
    """(pairs/s after the first batch, seconds to the first batch)."""
    t0 = time.perf_counter()
    with _make(kind, source, config, steps) as it:
        next(it)
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        n = sum(1 for _ in it)
        rest = time.perf_counter() - t1
    return n * config.batch_size / max(rest, 1e-9), first


def with_training(kind, source, config, train_step, make_state, key, steps: int) -> tuple[float, float, float]:
    """(mean wait s, mean step s, mean data preparation s) over the steps after the first."""
    waits, step_times, prep = [], [], []
    state = make_state()  # a fresh one: the step donates its input state
    with _make(kind, source, config, steps) as it:
        for step, batch, stats in it:
            t0 = time.perf_counter()
            arrays = {k: np.asarray(batch[k]) for k in ("image1", "image2", "matches", "valid")}
            state, metrics = train_step(state, arrays, key)
            jax.block_until_ready(metrics["loss"])
            if step > 0:
                waits.append(stats["wait_seconds"])
                step_times.append(time.perf_counter() - t0)
                prep.append(stats["data_seconds"])
    return float(np.mean(waits)), float(np.mean(step_times)), float(np.mean(prep))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.data", description=__doc__.split("\n")[0])
    p.add_argument("--data", default="scenes", help="the training source(s), as train.main's --data")
    p.add_argument("--crops", default="160x160,256x512", help="H x W crops, comma-separated")
    p.add_argument("--workers", default="0,1,2", help="data worker counts to compare")
    p.add_argument("--steps", type=int, default=6, help="training steps per setting (the first compiles)")
    p.add_argument("--data-steps", type=int, default=8, help="batches per data-only measurement")
    p.add_argument("--pairs", type=int, default=5, help="pairs timed for the one-pair cost")
    p.add_argument("--positives", type=int, default=1024)
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--step-seconds", type=float, default=0.03,
                   help="a step time to size the workers for (a GPU step at 256x512: tens of ms)")
    p.add_argument("--no-training", action="store_true", help="skip part 3 (the real training step)")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="also time the disk cache of records (a fresh folder inside DIR)")
    args = p.parse_args(argv)
    try:
        crops = [tuple(int(v) for v in c.lower().split("x")) for c in args.crops.split(",")]
        kinds = ["serial", *[str(int(w)) for w in args.workers.split(",")]]
    except ValueError:
        p.error(f"--crops must be HxW,HxW and --workers integers; got {args.crops!r}, {args.workers!r}")
    if args.steps < 2 or args.data_steps < 2 or args.pairs < 1:
        p.error("--steps and --data-steps must be at least 2 and --pairs at least 1")
    print(f"bench.data: --data {args.data}, batch {args.batch_size}, {args.positives} positives; {_load()}")
    for crop in crops:
        config = resolve(dataclasses.replace(
            TrainConfig(), data=args.data, crop_hw=crop, positives=args.positives,
            batch_size=args.batch_size, steps=max(args.steps, 2)))
        source = build_training_source(config)
        pair_s = pair_seconds(source, config, args.pairs)
        print(f"\n== {crop[0]}x{crop[1]}: one pair takes {pair_s * 1000:.0f} ms to prepare in one process "
              f"({1 / pair_s:.2f} pairs/s)")
        if args.cache:
            os.makedirs(args.cache, exist_ok=True)
            plain, cold, warm = cache_cpu_seconds(config, args.cache, args.pairs)
            print(f"disk cache, CPU s per pair over {args.pairs} pairs: uncached {plain:.3f}, "
                  f"cold (render + write) {cold:.3f}, warm (read) {warm:.4f}: "
                  f"warm / uncached {warm / plain:.3f}")
        print(f"{'pipeline':>10} | {'pairs/s':>8} | {'x one pair':>10} | {'start s':>7}")
        for kind in kinds:
            rate, first = data_only(kind, source, config, args.data_steps)
            name = "serial" if kind == "serial" else f"{kind} workers"
            print(f"{name:>10} | {rate:8.2f} | {rate * pair_s:10.2f} | {first:7.2f}")
        step_s = None
        if not args.no_training:
            mesh = step_lib.make_mesh(1)
            train_step = step_lib.jitted_train_step(config, mesh)
            make_state = lambda: jax.device_put(  # noqa: E731
                step_lib.initial_state(config, jax.random.key(0)), step_lib.state_sharding(mesh))
            key = jax.random.key(1)
            print(f"{'pipeline':>10} | {'waited s':>8} | {'step s':>7} | {'wait/step':>9} | {'prep s':>6}")
            for kind in kinds:
                wait, step_s_kind, prep = with_training(kind, source, config, train_step, make_state, key, args.steps)
                name = "serial" if kind == "serial" else f"{kind} workers"
                print(f"{name:>10} | {wait:8.4f} | {step_s_kind:7.3f} | {100 * wait / step_s_kind:8.2f}% | {prep:6.3f}")
                step_s = step_s_kind if step_s is None else min(step_s, step_s_kind)
        need = lambda t: math.ceil(pair_s * args.batch_size / t)  # noqa: E731
        sized = f"a {args.step_seconds * 1000:.0f} ms step needs {need(args.step_seconds)} worker(s)"
        if step_s is not None:
            sized = f"the step measured here ({step_s:.2f} s) needs {need(step_s)} worker(s); " + sized
        print(f"workers to feed a step of batch {args.batch_size} (one core each): {sized}")
    print(f"\nafter: {_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
