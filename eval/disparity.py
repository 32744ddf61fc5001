"""Cost-volume heads (``python -m train.disparity`` runs) on held-out stereo pairs.

    python -m eval.disparity RUN [MORE ...] [--out DIR] [--scale 0.5] [--rendered-pairs 8]
        [--max-disparity D] [--no-baselines] [--method wta,sgm] [--source KIND:DIR]

Disparity runs are scored on the held-out Middlebury motorcycle pair (the protocol's pair and
scale, :func:`eval.stereo.middlebury_ground_truth`: ``all`` valid ground truth and ``nonocc``)
and on held-out rendered pairs (:class:`sand_jax.data.rendered_stereo.RenderedStereo` at each
run's training size and range, drawn with the evaluation seed, which training never uses),
against winner-take-all on the *same* SAND features of the run (:func:`sand_jax.stereo.wta_disparity`,
the features as fine-tuned) and OpenCV's StereoBM and StereoSGBM, both as they come (EPE over the
pixels they predict) and filled to full density by the KITTI devkit's background interpolation
(:func:`sand_jax.evaluation.baselines.fill_background`, the way KITTI scores semi-dense methods). Metrics: EPE (px), bad-1/2/3
(% of ground-truth pixels with error above 1, 2, 3 px; unpredicted pixels count bad) and KITTI
2015's D1 (error > 3 px and > 5 %). The head runs over ``D`` levels (default: the smallest
multiple of 16 above the ground truth's largest disparity, at least the run's own), since its
layers are all convolutional along disparity.

``--method`` (default ``wta``; comma-separated ``wta``, ``sgm``, ``sgm-raw``) picks the rows read
from the run's own features beside the hourglass: WTA, and MC-CNN's pipeline on the SAND cost
(:func:`sand_jax.sgm.match`, semi-global matching and its refinement; ``sgm-raw``: SGM alone).
``--source kitti:DIR`` or ``--source middlebury:DIR`` (repeatable) scores every pair of a
rectified set with ground truth (:mod:`sand_jax.data.stereo_sets`; at ``--source-scale``, default
1) with the same rows, pooled over all its ground-truth pixels; every file is read and checked
before anything is computed.

Segmentation runs are scored on held-out rendered pairs: mIoU and per-class IoU (%).

Refused with a one-line error (exit 2) before anything is computed: a negative ``--seed``, a
``--scale`` at which the images are too small for OpenCV's matchers, two runs with the same
label, and a command that selects no data (``--no-middlebury --rendered-pairs 0`` without
``--source``).

Prints the tables; ``--out DIR`` writes ``disparity.json``, ``disparity.md`` and PNGs: per run
and method the Middlebury prediction and error map, per run one rendered pair (prediction,
error or labels).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from eval import common
from eval import stereo as stereo_eval
from eval.stereo import _panel, middlebury_ground_truth
from sand_jax import heads, sgm, stereo, visualize
from sand_jax.evaluation import protocol
from sand_jax.data.rendered_stereo import CLASSES, RenderedStereo
from sand_jax.models import split_label

METRICS = ("epe", "bad_1", "bad_2", "bad_3", "d1")
HEADERS = ["set", "method", "EPE", ">1px", ">2px", ">3px", "D1", "density"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.disparity",
                                description="Cost-volume heads on held-out stereo pairs vs WTA and OpenCV.")
    p.add_argument("runs", nargs="+", metavar="RUN", help="[LABEL=]train.disparity run directory or checkpoint step folder")
    p.add_argument("--scale", type=float, default=protocol.MIDDLEBURY_SCALE, help="Middlebury resize factor (default 0.5)")
    p.add_argument("--no-middlebury", action="store_true", help="skip the Middlebury pair")
    p.add_argument("--rendered-pairs", type=int, default=8, help="held-out rendered pairs per run (default 8; 0 skips)")
    p.add_argument("--max-disparity", type=int, default=0, help="levels D on Middlebury (0: from the ground truth)")
    p.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                   help="add StereoBM and StereoSGBM (default on)")
    p.add_argument("--seed", type=int, default=protocol.EVAL_SEED, help="seed of the rendered pairs (>= 0)")
    p.add_argument("--method", default="wta", help="rows from the run's features beside the hourglass: "
                   f"comma-separated, of {', '.join(stereo_eval.METHODS)} (default wta)")
    p.add_argument("--source", action="append", default=None, metavar="KIND:DIR",
                   help="also score every pair of kitti:DIR or middlebury:DIR (repeatable)")
    p.add_argument("--source-scale", type=float, default=1.0, help="resize factor of --source pairs (default 1)")
    stereo_eval.add_sgm_arguments(p)
    p.add_argument("--max-error", type=float, default=8.0, help="error map colour range (px)")
    p.add_argument("--out", default=None, help="write disparity.json/.md and PNGs here")
    return p


def load_run(arg: str) -> heads.HeadRun:
    """``[LABEL=]RUN``: a ``train.disparity`` run (its model labelled LABEL, or the folder's name)."""
    label, spec = split_label(arg)  # an empty LABEL is refused, not defaulted
    if not Path(spec).exists():
        raise common.EvalError(f"{spec}: no such run directory")
    run = heads.load_run(spec)
    return run._replace(model=run.model.with_label(label)) if label else run


def _row(set_name: str, method: str, s: dict) -> list[str]:
    return [set_name, method] + [common.fmt(s[k], 2) for k in METRICS] + [common.fmt(s["density"], 1)]


def _mean(scores: list[dict]) -> dict:
    return {k: float(np.nanmean([s[k] for s in scores])) for k in scores[0]}


def _safe(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


def _label_colours() -> np.ndarray:
    rng = np.random.default_rng(0)
    colours = rng.integers(40, 256, (256, 3)).astype(np.uint8)
    colours[255] = 0  # ignore: black
    return colours


def _run_methods(run: heads.HeadRun, left: np.ndarray, right: np.ndarray, n_disp: int, args):
    """``(row, disparity, valid or None, seconds)``: the hourglass, then ``--method``'s rows on
    the run's own features (the features' time counted in each)."""
    t0 = time.perf_counter()
    f1, f2 = common.dense(run.model, left), common.dense(run.model, right)
    t_feat = time.perf_counter() - t0
    d = max(n_disp, int(run.config["max_disparity"]))
    t0 = time.perf_counter()
    yield (f"{run.model.label}: hourglass", heads.predict(run.net(d), run.head, f1, f2, skip=run.skip), None,
           t_feat + time.perf_counter() - t0)
    names = {m: stereo_eval.method_name(m, args.sgm_params) for m in args.methods}
    params = args.sgm_params
    for method in args.methods:
        t0 = time.perf_counter()
        if method == "wta":
            pred = stereo.wta_disparity(f1, f2, max_disparity=n_disp).disparity
        else:
            p = params if method == "sgm" else stereo_eval.raw_params(params)
            pred = sgm.match(f1, f2, left, right, max_disparity=n_disp, group_sizes=run.model.group_sizes, params=p).disparity
        yield f"{run.model.label}: {names[method]}", pred, None, t_feat + time.perf_counter() - t0


def open_sources(args) -> list[stereo_eval.StereoSet]:
    """Every ``--source`` set, each file read and checked once (before any computation)."""
    return [stereo_eval.open_set(spec, args.source_scale) for spec in args.source or ()]


def evaluate_source(runs: list[heads.HeadRun], data: stereo_eval.StereoSet, spec: str, args, pngs: dict) -> dict:
    """The disparity runs' rows and OpenCV's on every pair of one ``--source`` set, pooled."""
    n_disp = args.max_disparity or 16 * int(math.ceil((data.d_max + 1) / 16))
    n_cv = 16 * int(math.ceil(n_disp / 16))
    pooled: dict[str, stereo_eval.Pooled] = {}
    seconds: dict[str, float] = {}
    first = True
    for pair in data.pairs():
        rows = []
        for run in runs:
            if run.task == "disparity":
                rows += list(_run_methods(run, pair.left, pair.right, n_disp, args))
        if args.baselines:
            rows += list(stereo_eval.opencv_methods(pair.left, pair.right, n_cv=n_cv, bm_block=9, sgbm_block=5))
        for method, pred, valid, t in rows:
            pooled.setdefault(method, stereo_eval.Pooled((1.0, 2.0, 3.0))).add(pred, valid, pair.disparity, pair.nonocc)
            seconds[method] = seconds.get(method, 0.0) + t
            if first:
                ok = np.ones_like(pair.nonocc) if valid is None else valid
                name = _safe(f"{spec.split(':', 1)[0]}_{pair.name}_{method}")
                pngs[f"source_{name}.png"] = _panel(pair.left, pair.disparity, pred, ok, float(n_disp),
                                                    args.max_error, method)
        first = False
    return {"description": data.description, "pairs": data.names, "max_disparity": n_disp,
            "methods": {m: {**acc.scores(), "seconds": seconds[m]} for m, acc in pooled.items()}}


def evaluate_middlebury(runs: list[heads.HeadRun], args, pngs: dict) -> dict:
    left, right, gt, nonocc = middlebury_ground_truth(args.scale)
    d_gt = float(np.nanmax(gt))
    n_disp = args.max_disparity or 16 * int(math.ceil((d_gt + 1) / 16))
    masks = {"all": np.isfinite(gt), "nonocc": nonocc}
    if args.baselines:
        stereo_eval.check_size(gt.shape, 16 * int(math.ceil(n_disp / 16)), 9, f"Middlebury at --scale {args.scale:g}")
    preds: dict[str, tuple[np.ndarray, np.ndarray | None, float]] = {}
    for run in runs:
        if run.task != "disparity":
            continue
        for method, pred, valid, seconds in _run_methods(run, left, right, n_disp, args):
            preds[method] = (pred, valid, seconds)
    if args.baselines:
        n_cv = 16 * int(math.ceil(n_disp / 16))
        # KITTI's protocol for semi-dense methods: scored as they come and at full density after the
        # devkit's background interpolation, so that EPE covers the same pixels as the dense heads'.
        for label, pred, valid, seconds in stereo_eval.opencv_methods(left, right, n_cv=n_cv, bm_block=9, sgbm_block=5):
            preds[label] = (pred, valid, seconds)
    out = {"image_hw": list(gt.shape), "max_disparity": n_disp, "methods": {}}
    for method, (pred, valid, seconds) in preds.items():
        out["methods"][method] = {name: heads.disparity_scores(pred, gt, m, valid) for name, m in masks.items()}
        out["methods"][method]["seconds"] = seconds
        ok = np.ones_like(gt, bool) if valid is None else valid
        pngs[f"middlebury_{_safe(method)}.png"] = _panel(left, gt, pred, ok, float(n_disp), args.max_error, method)
    return out


def evaluate_rendered(run: heads.HeadRun, args, pngs: dict) -> dict:
    c = run.config
    hw, d_max = tuple(int(x) for x in c["crop_hw"]), int(c["max_disparity"])
    # The pairs are drawn for the run's data range (below D when it trained with headroom).
    d_data = int(c.get("data_disparity") or d_max)
    source = RenderedStereo(image_hw=hw, max_disparity=d_data, strength=float(c.get("augment", 0.5)))
    net = run.net()
    if run.task == "segmentation":
        confusion = np.zeros((len(CLASSES),) * 2, np.int64)
        for i in range(args.rendered_pairs):
            r = source.get(args.seed, i)
            pred = np.argmax(heads.predict(net, run.head, common.dense(run.model, r.left), common.dense(run.model, r.right), skip=run.skip), -1)
            confusion += heads.confusion_matrix(pred, r.labels, len(CLASSES))
            if i == 0:
                colours = _label_colours()
                pngs[f"rendered_{_safe(run.model.label)}.png"] = visualize.mosaic([
                    visualize.labelled(visualize.to_uint8(r.left), "left image"),
                    visualize.labelled(colours[r.labels], "ground truth"),
                    visualize.labelled(colours[pred], f"{run.model.label}: classes")], columns=3)
        per_class, miou = heads.iou(confusion)
        return {"pairs": args.rendered_pairs, "miou": miou, "per_class_iou": dict(zip(CLASSES, per_class.tolist())),
                "pixels_per_class": dict(zip(CLASSES, confusion.sum(1).tolist()))}
    names = {m: stereo_eval.method_name(m, args.sgm_params) for m in args.methods}
    scores: dict[str, list] = {"hourglass": [], **{names[m]: [] for m in args.methods}}
    for i in range(args.rendered_pairs):
        r = source.get(args.seed, i)
        f1, f2 = common.dense(run.model, r.left), common.dense(run.model, r.right)
        valid = np.isfinite(r.disparity) & (r.disparity < d_max)
        pred = heads.predict(net, run.head, f1, f2, skip=run.skip)
        scores["hourglass"].append(heads.disparity_scores(pred, r.disparity, valid))
        for method in args.methods:
            if method == "wta":
                d = stereo.wta_disparity(f1, f2, max_disparity=d_max).disparity
            else:
                p = args.sgm_params if method == "sgm" else stereo_eval.raw_params(args.sgm_params)
                d = sgm.match(f1, f2, r.left, r.right, max_disparity=d_max, group_sizes=run.model.group_sizes,
                              params=p).disparity
            scores[names[method]].append(heads.disparity_scores(d, r.disparity, valid))
        if i == 0:
            gt = np.where(valid, r.disparity, np.nan)
            pngs[f"rendered_{_safe(run.model.label)}.png"] = _panel(r.left, gt, pred, np.ones_like(valid), float(d_max),
                                                              args.max_error, f"{run.model.label}: hourglass")
    return {"pairs": args.rendered_pairs, "image_hw": list(hw), "max_disparity": d_max,
            "methods": {k: _mean(v) for k, v in scores.items()}}


@common.cli("eval.disparity")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 < args.scale <= 1:
        raise common.EvalError(f"--scale must be in (0, 1], got {args.scale}")
    if args.rendered_pairs < 0 or args.max_disparity < 0 or (args.max_disparity and args.max_disparity % 16):
        raise common.EvalError("--rendered-pairs must be >= 0 and --max-disparity 0 or a positive multiple of 16")
    if args.seed < 0:
        raise common.EvalError(f"--seed must be >= 0, got {args.seed}")
    if not 0 < args.source_scale <= 1:
        raise common.EvalError(f"--source-scale must be in (0, 1], got {args.source_scale}")
    hw = (round(500 * args.scale), round(741 * args.scale))  # the bundled pair at --scale
    if not args.no_middlebury and min(hw) < stereo_eval.MIN_SIDE:
        raise common.EvalError(f"--scale {args.scale:g} makes the Middlebury pair {hw[0]}x{hw[1]} px, below the "
                               f"{stereo_eval.MIN_SIDE} px a side that OpenCV's matchers need")
    if args.no_middlebury and args.rendered_pairs == 0 and not args.source:
        raise common.EvalError("nothing to evaluate: --no-middlebury and --rendered-pairs 0 without --source")
    args.methods = stereo_eval.parse_methods(args.method)
    args.sgm_params = stereo_eval.sgm_params(args)
    common.check_out(args.out)
    runs = [load_run(a) for a in args.runs]
    labels = [r.model.label for r in runs]
    twice = sorted({x for x in labels if labels.count(x) > 1})
    if twice:
        raise common.EvalError(f"two runs are labelled {twice[0]!r}; name them apart with LABEL=RUN")
    sets = open_sources(args)
    pngs: dict[str, np.ndarray] = {}
    results: dict = {"runs": [{"label": r.model.label, "task": r.task, "step": r.config.get("step"),
                               "features": r.config.get("features") or "random"} for r in runs]}
    rows, seg_rows = [], []
    if not args.no_middlebury and any(r.task == "disparity" for r in runs):
        results["middlebury"] = mb = evaluate_middlebury(runs, args, pngs)
        for method, s in mb["methods"].items():
            rows.append(_row("middlebury all", method, s["all"]))
            rows.append(_row("middlebury nonocc", method, s["nonocc"]))
    for spec, data in zip(args.source or (), sets):
        results.setdefault("sources", {})[spec] = src = evaluate_source(runs, data, spec, args, pngs)
        for method, sc in src["methods"].items():
            rows.append(_row(f"{spec} all", method, sc["all"]))
            rows.append(_row(f"{spec} nonocc", method, sc["nonocc"]))
    if args.rendered_pairs:
        results["rendered"] = {}
        for run in runs:
            results["rendered"][run.model.label] = r = evaluate_rendered(run, args, pngs)
            if run.task == "disparity":
                for method, s in r["methods"].items():
                    rows.append(_row("rendered", f"{run.model.label}: {method}", s))
            else:
                seg_rows.append([run.model.label, common.fmt(r["miou"], 1)] + [common.fmt(v, 1) for v in r["per_class_iou"].values()])
    md = ["# Cost-volume heads", ""]
    if rows:
        title = "disparity (EPE px; bad-pixel rates, D1 and density %)"
        print(title)
        print(common.text_table(HEADERS, rows))
        md += [title, "", common.markdown_table(HEADERS, rows), ""]
    if seg_rows:
        seg_headers = ["run", "mIoU"] + list(CLASSES)
        title = f"segmentation on {args.rendered_pairs} held-out rendered pairs (IoU %)"
        print(title)
        print(common.text_table(seg_headers, seg_rows))
        md += [title, "", common.markdown_table(seg_headers, seg_rows), ""]
    written = common.write_outputs(args.out, "disparity", results, "\n".join(md))
    if args.out:
        for name, image in pngs.items():
            path = os.path.join(args.out, name)
            visualize.save_png(path, image)
            written.append(path)
    common.report_written(written)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
