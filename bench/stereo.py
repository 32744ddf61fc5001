"""Semi-global matching: speed against OpenCV's StereoSGBM, and the choice of its parameters.

``python -m bench.stereo [--hw 376x1248] [--disparities 128] [--runs 2]``
    times :func:`sand_jax.sgm.aggregate` (4 paths, adaptive penalties) on a KITTI-size cost
    volume and ``cv2.StereoSGBM`` (:func:`sand_jax.baselines.stereo_sgbm`) on a pair of the same
    size with the same disparities, in the same invocation, taking turns run by run; prints the
    median times, their ratio and the peak memory growth of the SGM call (Linux ``VmHWM``
    reset through ``/proc/self/clear_refs``, minus ``VmRSS`` before it), beside the size of one
    ``(H, W, D)`` float32 volume. The whole pipeline (:func:`sand_jax.sgm.match`: cost, both
    views' SGM, refinement) is timed once as well.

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
import os
import time

import jax
import numpy as np

from bench._common import machine_line, parse_sizes, time_interleaved
from eval import common
from sand_jax import baselines, protocol, sgm, stereo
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


def speed(args) -> None:
    (h, w), n = parse_sizes(args.hw)[0], args.disparities
    rng = np.random.default_rng(0)
    f2 = rng.normal(size=(h, w, 32)).astype(np.float32)
    f1 = np.roll(f2, 20, axis=1)
    cost = sgm.sand_cost(f1, f2, max_disparity=n)
    base = rng.uniform(size=(h // 4 + 1, (w + 20) // 4 + 1)).astype(np.float32)
    texture = np.kron(base, np.ones((4, 4), np.float32))[:h, : w + 20]
    right = np.repeat(texture[:, :w, None], 3, axis=2)
    left = np.repeat(texture[:, 20: w + 20, None], 3, axis=2)
    print(machine_line())
    print(f"cost volume {h}x{w}x{n} float32 = {cost.nbytes / 2**20:.0f} MiB")

    def run_sgm():
        return sgm.aggregate(cost, reference_image=left, matched_image=right)

    def run_cv():
        return baselines.stereo_sgbm(left, right, num_disparities=16 * ((n + 15) // 16), block_size=5)

    t0 = time.perf_counter()
    run_sgm()
    compile_s = time.perf_counter() - t0
    times = time_interleaved({"SGM (ours)": run_sgm, "StereoSGBM": run_cv}, warmup=1, runs=args.runs)
    med = {k: float(np.median(v)) for k, v in times.items()}
    peak = _peak_growth_mib(run_sgm)
    t0 = time.perf_counter()
    sgm.match(f1, f2, left, right, max_disparity=n)
    pipeline_s = time.perf_counter() - t0
    print(f"jax {jax.__version__}; first SGM call (compiling) {compile_s:.2f} s")
    print("| method | median s | runs |")
    print("|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {med[k]:.3f} | {', '.join(f'{x:.3f}' for x in v)} |")
    print(f"SGM / StereoSGBM time ratio: {med['SGM (ours)'] / med['StereoSGBM']:.1f}")
    print(f"SGM peak memory growth: {peak:.0f} MiB ({peak / (cost.nbytes / 2**20):.1f} volumes)")
    print(f"whole pipeline (cost, both views' SGM, LR check, subpixel, median, bilateral), once, "
          f"including the first (compiling) call of the right view's SGM: {pipeline_s:.2f} s")


def choose(args) -> None:
    assert CHOICE_SEED == protocol.EVAL_SEED + 1
    (h, w), n_disp = parse_sizes(args.hw)[0], args.disparities
    model = common.load_model(args.choose)
    source = RenderedStereo(image_hw=(h, w), max_disparity=args.data_disparity)
    pairs = []
    for i in range(args.pairs):
        r = source.get(CHOICE_SEED, i)
        valid = np.isfinite(r.disparity) & (r.disparity < n_disp)
        pairs.append((r, model.dense(r.left), model.dense(r.right), valid))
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
    for name, change in (("no LR check", dict(lr_check=False)), ("8 paths", dict(directions=8)),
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
    p.add_argument("--runs", type=int, default=2, help="timed runs of each method (default 2)")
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
