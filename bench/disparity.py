"""Disparity-network benchmark: time and peak memory per pair at 256x512 (issue #12).

    python -m bench.disparity [--size 256x512] [--max-disparity 64] [--width 16] [--runs 3]

Each mode runs in its own subprocess (so that its peak RSS, ``ru_maxrss``, is its own):

- ``features``: the SAND branch on both images (the baseline the others are divided by);
- ``predict``: features of both images + cost volume + stacked hourglass + soft argmin
  (inference, BN in inference mode: what ``eval.disparity`` runs per pair);
- ``frozen``: one training step of ``train.disparity`` with the SAND branch frozen;
- ``finetune``: one training step with the SAND branch fine-tuned too;
- ``sgbm``: OpenCV's StereoSGBM on the same pair (``sand_jax.evaluation.baselines.stereo_sgbm``).

Per mode: the median wall time of ``--runs`` calls after one warm-up (compilation excluded),
its ratio to ``features``, XLA's temporary buffer size of the compiled program
(``memory_analysis().temp_size_in_bytes``: the working memory of one call) and the
process's peak RSS (which includes compilation and the weights). The network is the default
run's (random 32D SAND branch, hourglass width 16, 1/4-scale volume); ``D`` defaults to 64
at 256x512. The load average is printed: other processes slow every mode alike only roughly,
so compare ratios of one invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import sand_jax
from bench._common import machine_line, print_table
from sand_jax import heads
from sand_jax.evaluation import baselines
from train import disparity
from train.disparity_config import DisparityConfig

MODES = ("features", "predict", "frozen", "finetune", "sgbm")


def _run_mode(mode: str, hw: tuple[int, int], max_disparity: int, width: int, runs: int) -> dict:
    h, w = hw
    rng = np.random.default_rng(0)
    left = rng.uniform(size=(h, w, 3)).astype(np.float32)
    right = np.roll(left, -8, axis=1)
    config = DisparityConfig(crop_hw=hw, max_disparity=max_disparity, width=width)
    temp = None
    if mode == "sgbm":
        fn = lambda: baselines.stereo_sgbm(left, right, num_disparities=max_disparity, block_size=5)  # noqa: E731
    else:
        sand_variables = sand_jax.init(jax.random.key(0), config.n_dims)
        sizes = (config.n_dims,)
        init_state, frozen_step, finetune_step = disparity.make_steps(config, sizes, False)
        state = init_state(jax.random.key(1), sand_variables)
        images = jnp.asarray(np.stack([left, right]))
        if mode == "features":
            compiled = jax.jit(sand_jax.features).lower(sand_variables, images).compile()
            fn = lambda: compiled(sand_variables, images).block_until_ready()  # noqa: E731
        elif mode == "predict":
            net = heads.head_from_config(disparity.head_config(config))
            skip = heads.downsample_features

            def apply(sand_v, head_v, images):
                f = sand_jax.features(sand_v, images)
                f1, f2 = f[:1], f[1:]
                s = skip(f1, net.downsample, pooling=net.pooling) if config.skip else None
                return net.apply(head_v, f1, f2, s, train=False)[-1]

            compiled = jax.jit(apply).lower(sand_variables, state["head"], images).compile()
            fn = lambda: compiled(sand_variables, state["head"], images).block_until_ready()  # noqa: E731
        else:
            d = np.full((1, h, w), 10.0, np.float32)
            batch = {"left": images[:1], "right": images[1:], "disparity": jnp.asarray(d),
                     "valid": jnp.ones((1, h, w), bool), "labels": jnp.zeros((1, h, w), jnp.int32)}
            step = frozen_step if mode == "frozen" else finetune_step
            compiled = step.lower(state, batch).compile()
            holder = {"state": state}

            def fn():
                holder["state"], metrics = compiled(holder["state"], batch)
                jax.block_until_ready(metrics["loss"])
        analysis = compiled.memory_analysis()
        temp = None if analysis is None else int(analysis.temp_size_in_bytes)
    fn()  # warm-up (allocator, caches); compilation happened above
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"mode": mode, "median_s": statistics.median(times), "times_s": times, "temp_bytes": temp,
            "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.disparity", description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="256x512", help="H x W (default %(default)s)")
    ap.add_argument("--max-disparity", type=int, default=64, help="disparity levels D, a multiple of 16")
    ap.add_argument("--width", type=int, default=16, help="hourglass width (default: the default run's)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated subset of " + ",".join(MODES))
    ap.add_argument("--_mode", default=None, help=argparse.SUPPRESS)  # one mode, in a subprocess
    args = ap.parse_args(argv)
    try:
        h, w = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        ap.error(f"--size must be HxW, got {args.size!r}")
    if h % 16 or w % 16 or args.max_disparity % 16 or args.max_disparity < 16 or args.runs < 1:
        ap.error("--size must be multiples of 16, --max-disparity a positive multiple of 16, --runs >= 1")
    if args._mode:
        print(json.dumps(_run_mode(args._mode, (h, w), args.max_disparity, args.width, args.runs)))
        return 0
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        ap.error(f"unknown --modes {unknown}; choose from {MODES}")
    print(machine_line())
    print(f"one pair at {h}x{w}, D = {args.max_disparity}, hourglass width {args.width}, "
          f"median of {args.runs} runs; load average before: {os.getloadavg()[0]:.2f}")
    results = {}
    for mode in modes:
        cmd = [sys.executable, "-m", "bench.disparity", "--size", args.size, "--max-disparity",
               str(args.max_disparity), "--width", str(args.width), "--runs", str(args.runs), "--_mode", mode]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{mode}: failed (exit {out.returncode}): {out.stderr.strip().splitlines()[-1:]}")
            continue
        results[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    base = results.get("features", {}).get("median_s")
    rows = []
    for mode, r in results.items():
        ratio = f"{r['median_s'] / base:.3g}" if base else "-"
        temp = "-" if r["temp_bytes"] is None else f"{r['temp_bytes'] / 2**20:.0f}"
        rows.append([mode, f"{r['median_s']:.3f}", ratio, temp, f"{r['peak_rss_bytes'] / 2**20:.0f}"])
    print_table(["mode", "s / pair", "x features", "XLA temp MiB", "peak RSS MiB"], rows)
    print(f"load average after: {os.getloadavg()[0]:.2f}; jax {jax.__version__}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
