"""Export and describe benchmark: onnxruntime against ``sand_jax.features``, describe's
throughput, and the peak memory of tiled against untiled features.

    python -m bench.export [--size 256x512] [--runs 5] [--describe-images 8]
                           [--large 1000x1500] [--tiles 1024,512,256] [--n-dims 32]
                           [--skip onnx,describe,tiles]

1. ONNX: the network with random weights converted once (``sand_jax.export.export_onnx``,
   symbolic batch) at ``--size``; then the median wall time of one batch-1 image through
   onnxruntime (CPU provider, default threads) and through ``sand_jax.features``, taking turns
   run by run after one warm-up each, their ratio and the outputs' max relative difference.
2. describe: ``--describe-images`` PNGs of ``--size`` written to a temporary folder and
   described by ``python -m sand_jax describe`` (in-process, batch size 4); images/s of a
   first run (with compilation) and of a second one (compiled).
3. Tiles: one subprocess per configuration computes the features of one ``--large`` image,
   untiled and then with each ``--tiles`` size, and reports its peak resident memory
   (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) and time; a baseline subprocess runs the
   network on a 64 x 64 image, so ``peak - baseline`` is the memory the large image costs.
   The tiled maps are compared with the untiled one (max relative difference).

The CPU may be shared with other processes: the figures are noisy, which the interleaving
and the ratios are meant to absorb.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import sand_jax
from bench._common import machine_line, parse_sizes, print_table, time_interleaved
from sand_jax import export, tiling


def _peak_child(args: argparse.Namespace) -> None:
    """Subprocess body: one features call (tiled or not), peak RSS and time as JSON."""
    h, w = parse_sizes(args.child_size)[0]
    variables = sand_jax.init(jax.random.key(0), args.n_dims)
    image = np.random.default_rng(0).random((h, w, 3), dtype=np.float32)
    t0 = time.perf_counter()
    if args.child_tile == "none":
        out = sand_jax.features(variables, image)
    else:
        out = tiling.features_tiled(variables, image, parse_sizes(args.child_tile)[0])
    out = np.asarray(out)
    seconds = time.perf_counter() - t0
    if args.child_save:
        np.save(args.child_save, out)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    print(json.dumps({"peak_mib": peak_kib / 1024, "seconds": seconds}))


def _run_child(size: str, tile: str, n_dims: int, save: str | None) -> dict:
    cmd = [sys.executable, "-m", "bench.export", "--child-size", size, "--child-tile", tile,
           "--n-dims", str(n_dims)]
    if save:
        cmd += ["--child-save", save]
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def bench_onnx(size: tuple[int, int], runs: int, n_dims: int) -> None:
    import onnxruntime as ort  # deferred: optional (the export extra); only this part needs it

    h, w = size
    variables = sand_jax.init(jax.random.key(0), n_dims)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sand.onnx"
        t0 = time.perf_counter()
        export.export_onnx(variables, path, hw=(h, w))
        convert_s = time.perf_counter() - t0
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        size_mb = path.stat().st_size / 1e6
    x = np.random.default_rng(0).random((1, h, w, 3), dtype=np.float32)
    xj = jax.numpy.asarray(x)
    fns = {
        "features": lambda: sand_jax.features(variables, xj).block_until_ready(),
        "onnxruntime": lambda: session.run(["features"], {"images": x}),
    }
    times = time_interleaved(fns, warmup=1, runs=runs)
    ref = np.asarray(sand_jax.features(variables, xj))
    got = session.run(["features"], {"images": x})[0]
    rel = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
    t_jax, t_ort = statistics.median(times["features"]), statistics.median(times["onnxruntime"])
    print(f"ONNX at {h}x{w}: conversion {convert_s:.1f} s, {size_mb:.1f} MB; medians of {runs} runs")
    print_table(
        ["size", "features s", "onnxruntime s", "ort / features", "max rel diff"],
        [[f"{h}x{w}", f"{t_jax:.3f}", f"{t_ort:.3f}", f"{t_ort / t_jax:.2f}", f"{rel:.1e}"]],
    )
    print("fastest runs: " + ", ".join(f"{k} {min(v):.3f} s" for k, v in times.items()) + "\n")


def bench_describe(size: tuple[int, int], count: int, n_dims: int) -> None:
    # deferred: Orbax and OpenCV stay out of the tiles children, whose peak RSS is the measurement
    from sand_jax.__main__ import main as sand_jax_main
    from sand_jax.data.formats import write_image

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        folder.mkdir()
        for i in range(count):
            write_image(folder / f"{i:03d}.png", rng.random((*size, 3)))
        rates = []
        for k in range(2):
            out = Path(tmp) / f"out{k}"
            stdout = io.StringIO()
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(io.StringIO()):
                status = sand_jax_main(
                    ["describe", f"random:{n_dims}", str(folder), "--out", str(out), "--quiet"])
            if status != 0:
                raise RuntimeError(f"describe exited {status}")
            line = stdout.getvalue().strip().splitlines()[-1]
            rates.append(line)
    print(f"describe, {count} PNGs of {size[0]}x{size[1]}, batch size 4:")
    print(f"  first run (compiling): {rates[0]}")
    print(f"  second run (compiled): {rates[1]}\n")


def bench_tiles(size: str, tiles: list[str], n_dims: int) -> None:
    print(f"peak memory at {size}, n_dims {n_dims} (one subprocess each; ru_maxrss):")
    base = _run_child("64x64", "none", n_dims, None)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = os.path.join(tmp, "untiled.npy")
        untiled = _run_child(size, "none", n_dims, ref_path)
        ref = np.load(ref_path)
        scale = float(np.max(np.abs(ref)))
        rows.append(["untiled", f"{untiled['peak_mib']:.0f}", f"{untiled['peak_mib'] - base['peak_mib']:.0f}",
                     f"{untiled['seconds']:.1f}", "1.00", "-"])
        for tile in tiles:
            path = os.path.join(tmp, f"tile{tile}.npy")
            got = _run_child(size, tile, n_dims, path)
            rel = float(np.max(np.abs(np.load(path) - ref)) / scale)
            rows.append([tile, f"{got['peak_mib']:.0f}", f"{got['peak_mib'] - base['peak_mib']:.0f}",
                         f"{got['seconds']:.1f}", f"{got['seconds'] / untiled['seconds']:.2f}", f"{rel:.1e}"])
    print(f"(baseline: the network on a 64x64 image, {base['peak_mib']:.0f} MiB)")
    print_table(["tile", "peak MiB", "peak - baseline MiB", "s (incl. compile)", "time / untiled",
                 "max rel diff"], rows)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="256x512", help="ONNX and describe image size (default %(default)s)")
    ap.add_argument("--runs", type=int, default=5, help="timed runs after one warm-up")
    ap.add_argument("--describe-images", type=int, default=8)
    ap.add_argument("--large", default="1000x1500", help="image size of the memory comparison")
    ap.add_argument("--tiles", default="1024x1024,512x512,256x256", help="comma-separated THxTW")
    ap.add_argument("--n-dims", type=int, default=32)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: onnx, describe, tiles")
    ap.add_argument("--child-size", help=argparse.SUPPRESS)
    ap.add_argument("--child-tile", help=argparse.SUPPRESS)
    ap.add_argument("--child-save", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_size:
        _peak_child(args)
        return
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    size = parse_sizes(args.size)[0]
    print(machine_line())
    print(f"load average at start: {os.getloadavg()[0]:.1f} (1 min)\n")
    t0 = time.perf_counter()
    if "onnx" not in skip:
        bench_onnx(size, args.runs, args.n_dims)
    if "describe" not in skip:
        bench_describe(size, args.describe_images, args.n_dims)
    if "tiles" not in skip:
        bench_tiles(args.large, [t.strip() for t in args.tiles.split(",")], args.n_dims)
    print(f"\n(total {time.perf_counter() - t0:.0f} s; load average at the end: {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
