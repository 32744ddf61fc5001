"""What the loss options cost per training step: the paper's loss, hard negatives, the
whole-image objective, and both, as ratios to the paper's loss in one invocation.

    python -m bench.losses [--crop 160x160] [--steps 4] [--rounds 2] [--hard-negatives 64]
                           [--whole-image-stride 4]

Each variant is ``train.step.jitted_train_step`` itself (the trainer's compiled step: network
forward and backward in training mode, the miner, the loss, Adam) on the same random batch of
one pair with 1024 positives. Variants run interleaved, ``--rounds`` times each, so a change in
the machine's load hits all of them; each row is the median step time and its ratio to the
paper-loss row of the same round. The compile of each variant (its first step) is left out.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import numpy as np

from train import step as step_lib
from train.config import TrainConfig, resolve


def variants(hard: int, stride: int) -> dict[str, dict]:
    return {
        "paper loss": {},
        f"+ hard negatives ({hard})": {"hard_negatives": hard},
        f"+ whole-image (stride {stride})": {"whole_image_weight": 1.0, "whole_image_stride": stride},
        "+ both": {"hard_negatives": hard, "whole_image_weight": 1.0, "whole_image_stride": stride},
    }


def make_batch(crop: tuple[int, int], n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    h, w = crop
    pts = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], -1)
    return {
        "image1": rng.uniform(size=(1, h, w, 3)).astype(np.float32),
        "image2": rng.uniform(size=(1, h, w, 3)).astype(np.float32),
        "matches": np.concatenate([pts, pts + rng.normal(size=pts.shape)], -1)[None].clip(0, min(h, w) - 1).astype(np.float32),
        "valid": np.ones((1, n), bool),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.losses", description=__doc__.split("\n\n")[0])
    p.add_argument("--crop", default="160x160")
    p.add_argument("--steps", type=int, default=4, help="timed steps per variant and round")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--hard-negatives", type=int, default=64)
    p.add_argument("--whole-image-stride", type=int, default=4)
    args = p.parse_args(argv)
    crop = tuple(int(v) for v in args.crop.lower().split("x"))
    if len(crop) != 2 or min(crop) < 16 or args.steps < 1 or args.rounds < 1:
        p.error("--crop must be HxW of at least 16 px; --steps and --rounds at least 1")
    mesh = step_lib.make_mesh(1)
    batch = jax.device_put(make_batch(crop, 1024), step_lib.batch_sharding(mesh))
    key = jax.random.key(1)
    runs = {}
    for name, fields in variants(args.hard_negatives, args.whole_image_stride).items():
        config = resolve(dataclasses.replace(TrainConfig(), crop_hw=crop, **fields))
        fn = step_lib.jitted_train_step(config, mesh)
        state = jax.device_put(step_lib.initial_state(config, jax.random.key(0)), step_lib.state_sharding(mesh))
        state, m = fn(state, batch, key)  # compile
        jax.block_until_ready(m["loss"])
        runs[name] = [fn, state, []]
    one, five, _ = os.getloadavg()
    print(f"bench.losses: {crop[0]}x{crop[1]}, 1024 positives, 32D-GL; load average {one:.2f} / {five:.2f} "
          f"on {os.cpu_count()} cores")
    for _ in range(args.rounds):
        for name, run in runs.items():
            fn, state, times = run
            for _ in range(args.steps):
                t0 = time.perf_counter()
                state, m = fn(state, batch, key)
                jax.block_until_ready(m["loss"])
                times.append(time.perf_counter() - t0)
            run[1] = state
    base = float(np.median(runs["paper loss"][2]))
    print(f"{'variant':<32} | {'step s':>7} | {'/ paper loss':>12}")
    for name, (_, _, times) in runs.items():
        t = float(np.median(times))
        print(f"{name:<32} | {t:7.3f} | {t / base:12.2f}")
    one, five, _ = os.getloadavg()
    print(f"after: load average {one:.2f} / {five:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
