"""Matcher benchmark: time and peak memory of mutual ratio-test matching at 20k x 20k.

``python -m bench.matching [--n 20000] [--dims 32,128,bin256] [--runs 3] [--methods ours,kornia,opencv]``

For each descriptor kind (float ``D`` dimensions, or ``binN``: N packed bits compared by
Hamming distance) two random sets of ``n`` descriptors (the second a noisy copy of the first
for half its rows, so that there are matches to find) are matched by

* ``ours``: :func:`sand_jax.matching.match_smnn` (th 0.9): chunked, no full distance matrix;
* ``kornia``: ``kornia.feature.match_smnn`` (float only; Hamming through ``dm``, which is the full
  matrix by definition), the baseline whose semantics ours follow; it forms the full matrix;
* ``opencv``: ``cv2.BFMatcher.knnMatch(k=2)`` both ways with the ratio and mutual tests in NumPy
  (``NORM_L2`` / ``NORM_HAMMING``).

Each method runs in a fresh subprocess (so peak memory is its own): it builds the data, makes a
first call (for JAX, compiling), then reports the peak RSS growth over a second, warm call
(Linux's ``VmHWM`` reset through ``/proc/self/clear_refs``, minus ``VmRSS`` before it) and the
median wall time of ``--runs`` further calls. The table gives
the ratios against the first method of ``--methods``, in the same run, and whether the matches
agree with it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

import sand_jax.matching as matching


def _data(n: int, kind: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    if kind.startswith("bin"):
        n_bytes = int(kind[3:]) // 8
        a = rng.integers(0, 256, size=(n, n_bytes), dtype=np.uint8)
        flips = np.packbits(rng.uniform(size=(n // 2, n_bytes * 8)) < 0.08, axis=1)
        b = rng.integers(0, 256, size=(n, n_bytes), dtype=np.uint8)
        b[: n // 2] = a[: n // 2] ^ flips
        return a, b, True
    d = int(kind)
    a = rng.normal(size=(n, d)).astype(np.float32)
    b = rng.normal(size=(n, d)).astype(np.float32)
    b[: n // 2] = a[: n // 2] + 0.3 * rng.normal(size=(n // 2, d)).astype(np.float32)
    return a, b, False


def _method(name: str, binary: bool):
    if name == "ours":
        return lambda a, b: matching.match_smnn(a, b, 0.9, binary=binary)[1]
    if name == "kornia":
        import torch  # deferred: optional (the torch extra), as kornia
        from kornia.feature import match_smnn

        torch.set_num_threads(os.cpu_count() or 1)
        if binary:
            def run(a, b):
                ta = torch.from_numpy(np.unpackbits(a, axis=1).astype(np.float32))
                tb = torch.from_numpy(np.unpackbits(b, axis=1).astype(np.float32))
                dm = (ta.sum(1)[:, None] + tb.sum(1)[None] - 2 * ta @ tb.T)  # Hamming, full matrix
                return match_smnn(ta[:, :1], tb[:, :1], 0.9, dm=dm)[1].numpy()
            return run
        return lambda a, b: match_smnn(torch.from_numpy(a), torch.from_numpy(b), 0.9)[1].numpy()
    if name == "opencv":
        import cv2

        norm = cv2.NORM_HAMMING if binary else cv2.NORM_L2
        bf = cv2.BFMatcher(norm)

        def two(x, y):
            m = bf.knnMatch(x, y, k=2)
            j = np.array([p[0].trainIdx for p in m])
            d = np.array([[p[0].distance, p[1].distance] for p in m], np.float64)
            return j, d[:, 0] / np.where(d[:, 1] > 0, d[:, 1], np.nan)

        def run(a, b):
            j12, r12 = two(a, b)
            j21, r21 = two(b, a)
            i = np.arange(len(a))
            keep = (j21[j12] == i) & (r12 <= 0.9) & (r21[j12] <= 0.9)
            return np.stack([i[keep], j12[keep]], axis=1)
        return run
    raise SystemExit(f"python -m bench.matching: error: unknown method {name!r}")


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _worker(name: str, n: int, kind: str, runs: int) -> None:
    a, b, binary = _data(n, kind)
    fn = _method(name, binary)
    t0 = time.perf_counter()
    idx = np.asarray(fn(a, b))  # the first call: compiles (JAX), allocates pools
    first = time.perf_counter() - t0
    # Peak of a warm call: Linux resets the high-water mark VmHWM on writing 5 to clear_refs.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_kib("VmRSS")
    np.asarray(fn(a, b))
    peak = _status_kib("VmHWM") - before
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn(a, b)
        times.append(time.perf_counter() - t0)
    rows = sorted(map(tuple, idx.tolist()))
    print(json.dumps({"first_s": first, "median_s": statistics.median(times) if times else first,
                      "peak_mib": peak / 1024, "matches": len(rows), "digest": hash(tuple(rows))}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.matching", description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=20000, help="descriptors per set (default 20000)")
    p.add_argument("--dims", default="32,128,bin256", help="kinds: D floats or binN bits (default 32,128,bin256)")
    p.add_argument("--runs", type=int, default=3, help="timed calls after the first (default 3)")
    p.add_argument("--methods", default="ours,kornia,opencv", help="the first is the ratios' baseline")
    p.add_argument("--worker", nargs=2, metavar=("METHOD", "KIND"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.n < 2 or args.runs < 0:
        p.error(f"--n must be >= 2 and --runs >= 0, got {args.n} and {args.runs}")
    if args.worker:
        _worker(args.worker[0], args.n, args.worker[1], args.runs)
        return 0
    methods = args.methods.split(",")
    print(f"smnn (th 0.9) of {args.n} x {args.n} descriptors; {os.cpu_count()} CPUs; median of {args.runs} calls "
          "after the first; peak = RSS growth over a warm call")
    print(f"{'kind':>7} {'method':>7} {'first s':>8} {'median s':>9} {'peak MiB':>9} {'time x':>7} "
          f"{'mem x':>6} {'matches':>8} same")
    for kind in args.dims.split(","):
        base = None
        for m in methods:
            cmd = [sys.executable, "-m", "bench.matching", "--n", str(args.n), "--runs", str(args.runs),
                   "--worker", m, kind]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode:
                last = (out.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{kind:>7} {m:>7} failed: {last}")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            base = base or r
            print(f"{kind:>7} {m:>7} {r['first_s']:8.2f} {r['median_s']:9.2f} {r['peak_mib']:9.0f} "
                  f"{r['median_s'] / base['median_s']:7.2f} {r['peak_mib'] / max(base['peak_mib'], 1):6.2f} "
                  f"{r['matches']:8d} {'yes' if r['digest'] == base['digest'] else 'no'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
