"""Inference benchmark: ``sand_jax.features`` against the PyTorch twin, same weights, same process.

    python -m bench.features [--sizes 256x512,376x1248] [--runs 3] [--n-dims 32]

Prints the float32 matmul rate of the machine through JAX (a 4096 x 4096 product), then per
image size: the median wall time of JAX and of PyTorch (eval mode, ``torch.inference_mode``),
their ratio, the FLOP count of the network (every convolution counted exactly from its shapes,
multiply-add = 2 FLOP; network.md gives about 127 / 375 GFLOP at 256x512 / 376x1248), the
achieved GFLOP/s and its percentage of the matmul rate. The first call of each size (JAX
compilation, PyTorch allocator warm-up) is excluded. The twin gets random weights that are
loaded into JAX through ``load_torch``, and the two outputs are checked to agree.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from bench._common import (
    jax_matmul_gflops,
    machine_line,
    parse_sizes,
    print_table,
    time_it,
    twin_module,
)

DEFAULT_SIZES = "256x512,376x1248"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated HxW (default %(default)s)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per size after one warm-up")
    ap.add_argument("--n-dims", type=int, default=32)
    ap.add_argument("--matmul-n", type=int, default=4096)
    ap.add_argument("--no-torch", action="store_true", help="time JAX only")
    args = ap.parse_args(argv)
    sizes = parse_sizes(args.sizes)

    import jax

    import sand_jax

    tt = twin_module()
    use_torch = not args.no_torch
    if use_torch:
        try:
            import torch
        except ImportError:
            use_torch = False
    if use_torch:
        # Whole-axis pooling where a window exceeds the map (as the port does); identical to
        # the published network wherever that one runs (sizes of at least ~153 px).
        model = tt.make(args.n_dims, seed=0, pool_fallback=True)
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "sand.pt")
            tt.save_published(model, path)
            variables = sand_jax.checkpoint.load_torch(path)
    else:
        variables = sand_jax.init(jax.random.key(0), args.n_dims)

    print(machine_line())
    t0 = time.perf_counter()
    mm = jax_matmul_gflops(args.matmul_n)
    print(f"JAX float32 matmul {args.matmul_n}x{args.matmul_n}: {mm:.1f} GFLOP/s")
    print(
        "(the CPU may be shared with other processes: figures are noisy; medians of "
        f"{args.runs} runs after 1 warm-up)\n"
    )

    rows = []
    for h, w in sizes:
        x = np.random.default_rng(0).random((1, h, w, 3), dtype=np.float32)
        xj = jax.numpy.asarray(x)
        gflop = tt.conv_flops(h, w, args.n_dims) / 1e9
        t_jax, _ = time_it(
            lambda: sand_jax.features(variables, xj).block_until_ready(), warmup=1, runs=args.runs
        )
        row = [f"{h}x{w}", f"{t_jax:.3f}"]
        if use_torch:
            xt = tt.to_nchw(x)
            with torch.inference_mode():
                t_torch, _ = time_it(lambda: model(xt), warmup=1, runs=args.runs)
                ref = tt.to_nhwc(model(xt))
            out = np.asarray(sand_jax.features(variables, xj))
            rel = float(np.max(np.abs(out - ref)) / np.max(np.abs(ref)))
            row += [f"{t_torch:.3f}", f"{t_jax / t_torch:.2f}"]
        else:
            row += ["-", "-"]
        row += [f"{gflop:.1f}", f"{gflop / t_jax:.1f}", f"{100 * gflop / t_jax / mm:.0f}%"]
        if use_torch:
            row += [f"{gflop / t_torch:.1f}", f"{100 * gflop / t_torch / mm:.0f}%", f"{rel:.1e}"]
        rows.append(row)

    header = ["size", "JAX s", "torch s", "JAX/torch", "GFLOP", "JAX GFLOP/s", "JAX % mm"]
    if use_torch:
        header += ["torch GFLOP/s", "torch % mm", "max rel diff"]
    print_table(header, rows)
    print(f"\n(total {time.perf_counter() - t0:.0f} s; GFLOP counts convolutions exactly, 2 per MAC)")


if __name__ == "__main__":
    main()
