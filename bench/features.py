"""Inference benchmark: ``sand_jax.features`` against the PyTorch twin, same weights, same process.

    python -m bench.features [--sizes 256x512,376x1248] [--runs 3] [--n-dims 32]
                             [--dtypes float32,bfloat16] [--conv-impls onednn,custom] [--grad]

Prints the float32 matmul rate of the machine through JAX (the best of 2048^2 and 4096^2
products, best of 5 runs each; PyTorch's for reference), then per
image size: the median wall time of JAX and of PyTorch (eval mode, ``torch.inference_mode``),
their ratio, the FLOP count of the network (every convolution counted exactly from its shapes,
multiply-add = 2 FLOP; about 127 / 375 GFLOP at 256x512 / 376x1248), the
achieved GFLOP/s and its percentage of the matmul rate. The first call of each size (JAX
compilation, PyTorch allocator warm-up) is excluded, and the two take turns run by run so
that load from other processes falls on both alike. The twin gets random weights that are
loaded into JAX through ``load_torch``, and the two outputs are checked to agree.

Rows: JAX in each ``--dtypes`` compute dtype (``features(..., dtype=...)``; float32 once per
``--conv-impls`` implementation, ``onednn`` the library's default), PyTorch in float32
and, when bfloat16 is asked for, under ``torch.autocast("cpu", dtype=torch.bfloat16)``, all
interleaved run by run; every row's time is divided by both torch rows', and its output is
compared with XLA's float32 one (relative L2 difference). ``--grad`` adds the gradient rows
(issues 18, 30): a user's ``jax.jit(jax.grad(...))`` over ``features`` for two images, per
implementation, compiled with XLA's defaults and with ``sand_jax.nn.precision.compiler_options``,
against torch's backward.
"""

from __future__ import annotations

import argparse
import statistics
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import sand_jax
from bench._common import (
    jax_matmul_gflops,
    machine_line,
    parse_sizes,
    print_table,
    time_interleaved,
    torch_matmul_gflops,
    twin_module,
)
from sand_jax.nn.conv import check_impl
from sand_jax.nn.precision import compiler_options

DEFAULT_SIZES = "256x512,376x1248"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated HxW (default %(default)s)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per size after one warm-up")
    ap.add_argument("--n-dims", type=int, default=32)
    ap.add_argument(
        "--matmul-n",
        default="2048,4096",
        help="matmul sizes for the reference rate; the best one is used (default %(default)s)",
    )
    ap.add_argument("--no-torch", action="store_true", help="time JAX only")
    ap.add_argument(
        "--dtypes", default="float32,bfloat16",
        help="JAX compute dtypes, one row each; with bfloat16, torch under "
             "autocast(bfloat16) gets a row too (default %(default)s)",
    )
    ap.add_argument(
        "--conv-impls", default="onednn,custom",
        help="sand_jax.nn.conv implementations of the float32 rows (the first is the library's "
             "default, 'onednn'; default %(default)s)",
    )
    ap.add_argument(
        "--grad", action="store_true",
        help="also time a user's jax.jit(jax.grad(mean(features**2))) over two images, with "
             "XLA's defaults and with sand_jax.nn.precision.compiler_options, against torch",
    )
    args = ap.parse_args(argv)
    sizes = parse_sizes(args.sizes)
    try:
        impls = [check_impl(i.strip()) for i in args.conv_impls.split(",") if i.strip()]
    except ValueError as e:
        ap.error(f"--conv-impls: {e}")
    if not impls:
        ap.error("--conv-impls: name at least one implementation")
    args.impls = impls

    tt = twin_module()
    use_torch = not args.no_torch
    if use_torch:
        try:
            import torch  # deferred: optional (the torch extra); --no-torch runs without it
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
    rates = {int(n): jax_matmul_gflops(int(n)) for n in args.matmul_n.split(",")}
    mm = max(rates.values())
    print(
        "JAX float32 matmul (best of 5): "
        + ", ".join(f"{n}x{n} {r:.1f} GFLOP/s" for n, r in rates.items())
        + f"; reference for '% mm': {mm:.1f} GFLOP/s"
    )
    if use_torch:
        print(
            "torch float32 matmul (best of 5): "
            + ", ".join(f"{n}x{n} {torch_matmul_gflops(n):.1f} GFLOP/s" for n in rates)
        )
    print(
        "(the CPU may be shared with other processes: figures are noisy; medians of "
        f"{args.runs} runs after 1 warm-up)\n"
    )

    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    rows, mins = [], []
    for h, w in sizes:
        x = np.random.default_rng(0).random((1, h, w, 3), dtype=np.float32)
        xj = jax.numpy.asarray(x)
        gflop = tt.conv_flops(h, w, args.n_dims) / 1e9
        fns, runs = {}, {}
        for dt in dtypes:
            # float32 once per implementation; bfloat16 with the default (its oneDNN path).
            for impl in (impls if dt == "float32" else impls[:1]):
                name = f"jax {dt}" + (f" {impl}" if dt == "float32" else "")
                runs[name] = (lambda dt=dt, impl=impl: sand_jax.features(variables, xj, dtype=dt, conv_impl=impl))
                fns[name] = (lambda r=runs[name]: r().block_until_ready())
        if use_torch:
            xt = tt.to_nchw(x)

            def run_torch():
                with torch.inference_mode():
                    return model(xt)

            def run_autocast():
                with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
                    return model(xt)

            fns["torch float32"] = run_torch
            if "bfloat16" in dtypes:
                fns["torch autocast bf16"] = run_autocast
        # All implementations take turns run by run (time_interleaved), so that load from
        # other processes falls on each alike.
        times = time_interleaved(fns, warmup=1, runs=args.runs)
        med = {k: statistics.median(v) for k, v in times.items()}
        mins.append(f"{h}x{w}: " + ", ".join(f"{k} {min(v):.3f} s" for k, v in times.items()))
        ref = np.asarray(sand_jax.features(variables, xj, conv_impl="xla"))  # XLA's float32
        outs = {name: np.asarray(run()) for name, run in runs.items()}
        if use_torch:
            outs["torch float32"] = tt.to_nhwc(run_torch())
            if "bfloat16" in dtypes:
                outs["torch autocast bf16"] = tt.to_nhwc(run_autocast().float())
        for name, t in med.items():
            out = outs[name]
            rel = float(np.linalg.norm(out - ref) / np.linalg.norm(ref))
            row = [f"{h}x{w}", name, f"{t:.3f}"]
            row += [f"{t / med[k]:.2f}" if k in med else "-" for k in ("torch float32", "torch autocast bf16")]
            row += [f"{gflop:.1f}", f"{gflop / t:.1f}", f"{100 * gflop / t / mm:.0f}%", f"{rel:.1e}"]
            rows.append(row)

    header = ["size", "impl", "s", "/ torch fp32", "/ torch autocast", "GFLOP", "GFLOP/s",
              "% fp32 mm", "rel. L2 diff vs XLA fp32"]
    print_table(header, rows)
    print("fastest runs: " + "; ".join(mins))
    if args.grad:
        _grad_rows(args, variables, model if use_torch else None, sizes, tt)
    print(f"\n(total {time.perf_counter() - t0:.0f} s; GFLOP counts convolutions exactly, 2 per MAC; "
          f"load average at the end: {os.getloadavg()[0]:.1f})")


def _grad_rows(args, variables, model, sizes, tt) -> None:
    """A user's gradient of ``mean(features(v, x) ** 2)`` w.r.t. the parameters, for two
    images of each size, compiled with ``jax.jit`` in user code: under XLA's defaults and with
    ``sand_jax.nn.precision.compiler_options`` (the trainer's options), against PyTorch's
    backward of the same loss (eval-mode batch norm, as ``features``)."""
    rows = []
    for h, w in sizes:
        x = np.random.default_rng(0).random((2, h, w, 3), dtype=np.float32)
        xj = jnp.asarray(x)

        def loss(params, dtype="float32", impl="onednn"):
            dense = sand_jax.features({**variables, "params": params}, xj, dtype=dtype, conv_impl=impl)
            return jnp.mean(dense ** 2)

        fns = {}
        for dt in args.dtypes.split(","):
            for impl in (args.impls if dt == "float32" else args.impls[:1]):
                for label, opts in (("XLA defaults", None), ("compiler_options", compiler_options((h, w)))):
                    g = jax.jit(jax.grad(lambda p, dt=dt, impl=impl: loss(p, dt, impl)), compiler_options=opts or None)
                    fns[f"jax {dt} {impl}, {label}"] = (lambda g=g: jax.block_until_ready(g(variables["params"])))
        if model is not None:
            import torch  # deferred: optional (the torch extra)

            xt = tt.to_nchw(x)

            def torch_grad(autocast=False):
                model.zero_grad(set_to_none=True)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                    out = model(xt)
                (out.float() ** 2).mean().backward()

            fns["torch float32"] = torch_grad
            if "bfloat16" in args.dtypes:
                fns["torch autocast bf16"] = lambda: torch_grad(True)
        times = time_interleaved(fns, warmup=1, runs=args.runs)
        med = {k: statistics.median(v) for k, v in times.items()}
        for name, t in med.items():
            rows.append([f"2x{h}x{w}", name, f"{t:.2f}"] + [
                f"{t / med[k]:.2f}" if k in med else "-" for k in ("torch float32", "torch autocast bf16")])
    print("\nUser-side gradient of mean(features(v, x)**2), two images, jax.jit in user code:")
    print_table(["size", "impl", "s", "/ torch fp32", "/ torch autocast"], rows)


if __name__ == "__main__":
    main()
