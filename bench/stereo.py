"""Semi-global matching: speed against OpenCV's StereoSGBM, and the choice of its parameters.

``python -m bench.stereo [--hw 376x1248] [--disparities 128] [--runs 3] [--no-scan]``
    times, on a KITTI-size pair and its SAND-style cost volume, in one invocation and taking
    turns run by run: OpenCV's StereoSGBM (:func:`sand_jax.evaluation.baselines.stereo_sgbm`, its whole
    pipeline, with the same disparities), SGM alone (:func:`sand_jax.sgm.aggregate`, adaptive
    penalties) with 4 and 8 paths in the compiled kernel (:mod:`sand_jax.sgm_cpu`) and with 4
    paths in the ``lax.scan`` recursion GPUs run, and SAND's whole pipeline
    (:func:`sand_jax.sgm.match` with the defaults: cost, both views' SGM, left-right check,
    subpixel, median, bilateral; then with the right view read from the left volume, the
    ``sand+census`` cost and the census alone). Prints the median wall and CPU (this process, all threads)
    seconds, each as a ratio to StereoSGBM's in the same invocation, and the peak memory growth
    of each method's first call in a fresh process (Linux ``VmHWM`` reset through
    ``/proc/self/clear_refs``, minus ``VmRSS`` before it), beside the size of one ``(H, W, D)``
    float32 volume.

``python -m bench.stereo --choose MODEL [--pairs 8] [--hw 128x256]``
    scores a small grid of SGM parameters on rendered stereo pairs drawn with
    :data:`CHOICE_SEED` (``protocol.EVAL_SEED + 1``: neither training, which uses its run seed,
    nor ``eval.disparity``'s held-out rendered pairs, which use ``EVAL_SEED``, draw them),
    never on an evaluation pair: first ``(P1, P2)`` at ``--scales`` times MC-CNN's values, then
    ``P2 / P1`` at 5 and 20, then one change at a time from the best (no left-right check, 8
    paths, cross-based aggregation, no bilateral filter, no slant, the raw cosine cost, SGM alone). Prints bad-2 / bad-3 (% of ground-truth pixels) and EPE,
    pooled over the pairs, for each setting and WTA on the same features.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import subprocess
import sys
import time

import jax
import numpy as np

from bench._common import machine_line, parse_sizes
from eval import common
from sand_jax import sgm, sgm_cpu, stereo
from sand_jax.evaluation import baselines, protocol
from sand_jax.data.rendered_stereo import RenderedStereo

CHOICE_SEED = 20190616 + 1  # protocol.EVAL_SEED + 1 (checked in main)


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def _peak_growth_mib(fn) -> float:
    """Peak RSS growth of ``fn()`` in MiB (NaN where /proc cannot reset the high-water mark)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return float("nan")
    before = _status_kib("VmRSS")
    fn()
    return (_status_kib("VmHWM") - before) / 1024


def _interleaved(fns: dict, *, runs: int) -> dict[str, tuple[list[float], list[float]]]:
    """(wall s, CPU s of this process) per run of each ``fn()``, the functions taking turns run
    by run, so that load from other processes falls on all of them alike (one warm-up each)."""
    for fn in fns.values():
        fn()
    out = {name: ([], []) for name in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            out[name][0].append(time.perf_counter() - t0)
            out[name][1].append(time.process_time() - c0)
    return out


def _methods(args):
    """The inputs and the timed methods of :func:`speed`: (cost volume, {name: fn})."""
    (h, w), n = parse_sizes(args.hw)[0], args.disparities
    rng = np.random.default_rng(0)
    f2 = rng.normal(size=(h, w, 32)).astype(np.float32)
    f1 = np.roll(f2, 20, axis=1)
    cost = sgm.sand_cost(f1, f2, max_disparity=n)
    base = rng.uniform(size=(h // 4 + 1, (w + 20) // 4 + 1)).astype(np.float32)
    texture = np.kron(base, np.ones((4, 4), np.float32))[:h, : w + 20]
    right = np.repeat(texture[:, :w, None], 3, axis=2)
    left = np.repeat(texture[:, 20: w + 20, None], 3, axis=2)
    # The lax.scan recursion (what GPUs, and CPUs without a compiler, run) on the same inputs.
    dirs4 = sgm.DIRECTIONS[4]
    gl, gr = (jax.numpy.asarray(g) for g in sgm._gradients(h, w, dirs4, left, right, "bench"))
    d = sgm.DEFAULT_PARAMS
    p = jax.numpy.asarray(np.array([d.p1, d.p2, d.tau, d.q1, d.q2, d.slant], np.float32))
    scan = jax.jit(functools.partial(sgm._scan_paths, directions=dirs4, sign=-1, shear=False))
    cost_dev = sgm_cpu.to_device(cost)
    n_cv = 16 * ((n + 15) // 16)
    fns = {
        "StereoSGBM (OpenCV, whole pipeline)": lambda: baselines.stereo_sgbm(
            left, right, num_disparities=n_cv, block_size=5),
        "SGM alone, 4 paths (kernel)": lambda: sgm.aggregate(cost, reference_image=left, matched_image=right),
        "SGM alone, 8 paths (kernel)": lambda: sgm.aggregate(cost, reference_image=left, matched_image=right,
                                                             directions=8),
        "SGM alone, 4 paths (lax.scan)": lambda: jax.block_until_ready(scan(cost_dev, gl, gr, p)),
        "SAND pipeline (sgm.match, defaults)": lambda: sgm.match(f1, f2, left, right, max_disparity=n),
        "SAND pipeline, right view from the left volume": lambda: sgm.match(
            f1, f2, left, right, max_disparity=n, params=dataclasses.replace(d, right_view="left")),
        "SAND pipeline, sand+census cost": lambda: sgm.match(
            f1, f2, left, right, max_disparity=n, params=dataclasses.replace(d, cost="sand+census")),
        "pipeline, census cost alone": lambda: sgm.match(
            f1, f2, left, right, max_disparity=n, params=dataclasses.replace(d, cost="census")),
    }
    if args.no_scan:
        del fns["SGM alone, 4 paths (lax.scan)"]
    return cost, fns


def _peak_in_child(args, index: int) -> float:
    """The peak memory growth of the first call of method ``index`` in a fresh process (a
    warm process reuses what earlier calls freed, which hides it), MiB."""
    cmd = [sys.executable, "-m", "bench.stereo", "--hw", args.hw, "--disparities", str(args.disparities),
           "--peak-of", str(index)] + (["--no-scan"] if args.no_scan else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return float("nan")
    return float(proc.stdout.strip().splitlines()[-1])


def speed(args) -> None:
    cost, fns = _methods(args)
    if args.peak_of is not None:
        fn = list(fns.values())[args.peak_of]
        print(f"{_peak_growth_mib(fn):.1f}")
        return
    print(machine_line())
    print(f"cost volume {'x'.join(map(str, cost.shape))} float32 = {cost.nbytes / 2**20:.0f} MiB; SGM kernel: "
          f"{sgm_cpu.build_problem() or f'built, {sgm_cpu.default_threads()} threads'}")
    times = _interleaved(fns, runs=args.runs)
    peaks = {name: _peak_in_child(args, i) for i, name in enumerate(fns)}
    ref = next(iter(fns))
    med = {k: (float(np.median(v[0])), float(np.median(v[1]))) for k, v in times.items()}
    print(f"jax {jax.__version__}; {args.runs} runs each after one warm-up, taking turns; CPU s: this "
          "process's CPU time (all its threads), less sensitive than wall time to other load; memory: "
          "the peak RSS growth of a first call in a fresh process (compiling included)")
    print("| method | median wall s | / SGBM | median CPU s | / SGBM | peak memory growth MiB |")
    print("|---|---|---|---|---|---|")
    for k in fns:
        print(f"| {k} | {med[k][0]:.3f} | {med[k][0] / med[ref][0]:.2f} | {med[k][1]:.3f} | "
              f"{med[k][1] / med[ref][1]:.2f} | {peaks[k]:.0f} |")
    for k, (wall, cpu) in times.items():
        print(f"{k}: wall {', '.join(f'{x:.3f}' for x in wall)}; CPU {', '.join(f'{x:.3f}' for x in cpu)}")
    print(f"(one (H, W, D) float32 volume is {cost.nbytes / 2**20:.0f} MiB)")


def choose(args) -> None:
    assert CHOICE_SEED == protocol.EVAL_SEED + 1
    (h, w), n_disp = parse_sizes(args.hw)[0], args.disparities
    model = common.load_model(args.choose)
    source = RenderedStereo(image_hw=(h, w), max_disparity=args.data_disparity)
    pairs = []
    for i in range(args.pairs):
        r = source.get(CHOICE_SEED, i)
        valid = np.isfinite(r.disparity) & (r.disparity < n_disp)
        pairs.append((r, common.dense(model, r.left), common.dense(model, r.right), valid))
    print(machine_line())
    print(f"model {args.choose}; {args.pairs} rendered pairs {h}x{w} (seed {CHOICE_SEED}), data range "
          f"{args.data_disparity}, D = {n_disp}; pooled over the valid ground truth below D")

    def score(fn):
        errs = np.concatenate([np.abs(fn(r, f1, f2) - r.disparity)[v] for r, f1, f2, v in pairs])
        return {"bad_2": 100 * float((errs > 2).mean()), "bad_3": 100 * float((errs > 3).mean()),
                "epe": float(errs.mean())}

    rows = []

    def add(name, params):
        t0 = time.perf_counter()
        s = score(lambda r, f1, f2: sgm.match(f1, f2, r.left, r.right, max_disparity=n_disp,
                                              group_sizes=model.group_sizes, params=params).disparity)
        rows.append((name, params, s, time.perf_counter() - t0))
        print(f"| {name} | {s['bad_2']:.2f} | {s['bad_3']:.2f} | {s['epe']:.3f} |", flush=True)
        return s

    print("| setting | bad-2 % | bad-3 % | EPE |")
    print("|---|---|---|---|")
    s = score(lambda r, f1, f2: stereo.wta_disparity(f1, f2, max_disparity=n_disp).disparity)
    print(f"| WTA | {s['bad_2']:.2f} | {s['bad_3']:.2f} | {s['epe']:.3f} |")
    d = sgm.DEFAULT_PARAMS
    grid = []
    for a in args.scales:
        p = dataclasses.replace(d, p1=d.p1 * a, p2=d.p2 * a)
        grid.append((add(f"P1 {p.p1:.4g}, P2 {p.p2:.4g}", p)["bad_2"], p))
    best = min(grid, key=lambda t: t[0])[1]
    for ratio in (5.0, 20.0):
        p = dataclasses.replace(best, p2=best.p1 * ratio)
        grid.append((add(f"P1 {p.p1:.4g}, P2 {p.p2:.4g}", p)["bad_2"], p))
    best = min(grid, key=lambda t: t[0])[1]
    for name, change in (("no LR check", dict(lr_check=False)), ("right view from the left volume",
                                                                 dict(right_view="left")),
                         ("8 paths", dict(directions=8)), ("sand+census cost", dict(cost="sand+census")),
                         ("census cost alone", dict(cost="census")),
                         ("CBCA x2 before SGM", dict(cbca_before=2)), ("no bilateral", dict(blur_sigma=0.0)),
                         ("no slant (V = 1)", dict(slant=1.0)), ("raw cosine cost", dict(normalize_cost=False)),
                         ("SGM alone (no refinement)", dict(lr_check=False, subpixel=False, median=0, blur_sigma=0.0))):
        add(f"best grid + {name}", dataclasses.replace(best, **change))
    top = min(rows, key=lambda r: r[2]["bad_2"])
    print(f"best by bad-2: {top[0]} ({top[2]['bad_2']:.2f} %); grid best P1 {best.p1:g}, P2 {best.p2:g}")


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m bench.stereo", description=__doc__.split("\n\n")[0])
    p.add_argument("--hw", default=None, help="H x W (default 376x1248; --choose: 128x256)")
    p.add_argument("--disparities", type=int, default=None, help="D (default 128; --choose: 64)")
    p.add_argument("--runs", type=int, default=3, help="timed runs of each method (default 3)")
    p.add_argument("--no-scan", action="store_true", help="skip the lax.scan path (slow on CPUs)")
    p.add_argument("--peak-of", type=int, default=None, help=argparse.SUPPRESS)  # the memory child
    p.add_argument("--choose", default=None, metavar="MODEL", help="score the parameter grid for MODEL")
    p.add_argument("--pairs", type=int, default=8, help="--choose: rendered pairs (default 8)")
    p.add_argument("--data-disparity", type=int, default=40, help="--choose: the pairs' data range (default 40)")
    p.add_argument("--scales", type=float, nargs="+", default=[1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0],
                   help="--choose: multiples of MC-CNN's (P1, P2) tried first")
    args = p.parse_args()
    if args.choose:
        args.hw, args.disparities = args.hw or "128x256", args.disparities or 64
        choose(args)
    else:
        args.hw, args.disparities = args.hw or "376x1248", args.disparities or 128
        speed(args)


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    main()
