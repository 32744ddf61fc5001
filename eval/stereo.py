"""Stereo from dense descriptors (paper section 4): WTA and SGM, against OpenCV.

    python -m eval.stereo RUN_OR_CHECKPOINT [MORE ...] [--method wta,sgm] [--source KIND:DIR]
        [--scale S] [--lr-check PX] [--subpixel] [--out DIR]

For each model, dense features of the left and right images give the matching cost of every
disparity ``delta in [0, D)``. ``--method`` picks how a disparity is read from it (default
``wta``; several, comma-separated):

* ``wta``: the cheapest ``||F1(x, y) - F2(x - delta, y)||`` (:func:`sand_jax.stereo.wta_disparity`,
  optionally sub-pixel and with a left-right check, ``--subpixel``, ``--lr-check``);
* ``sgm``: MC-CNN's pipeline on the SAND cost (:func:`sand_jax.sgm.match`: semi-global matching
  with image-adaptive penalties, the left-right check with interpolation, subpixel enhancement,
  median and bilateral filters; the defaults of :data:`sand_jax.sgm.DEFAULT_PARAMS`, chosen on
  held-out rendered pairs, never on an evaluation pair);
* ``sgm-raw``: the same semi-global matching without any refinement (argmin of the aggregated cost).

The random-init network (``--no-random-init``) and OpenCV's StereoBM and StereoSGBM
(``--no-baselines``), as they come and filled to full density by the KITTI devkit's background
interpolation (:func:`sand_jax.evaluation.baselines.fill_background`), run on the same pairs with the same ``D``.

Data: by default the bundled Middlebury motorcycle pair at ``--scale`` 0.5; ``--source
kitti:DIR`` (the KITTI stereo layout) or ``--source middlebury:DIR`` (Middlebury 2014 scenes)
scores every pair of a folder instead (:mod:`sand_jax.data.stereo_sets`; ``--scale`` defaults
to 1 there). Every file is read and checked (missing image, left / right size mismatch,
unreadable PNG or PFM: one-line error, exit 2) before anything is computed or written.

Ground truth of the bundled pair: the disparity area-averaged to the evaluated size where every
contributing full-resolution pixel is valid, and scaled by the width ratio (the convention of
:mod:`sand_jax.data.middlebury`). Two masks: ``all`` valid ground truth, and ``nonocc``, which
drops pixels occluded in the right image (the bundled pair: the z-buffer test the Middlebury
records use; a source: its non-occlusion map). Metrics, pooled over every ground-truth pixel of
the set: bad-pixel rates (error > 1, 2, 3, 4 px, pixels without an estimate counted bad), KITTI's
D1 (> 3 px and > 5 %), EPE over pixels with an estimate, and density (percentage of
ground-truth pixels with an estimate). ``D`` defaults to the smallest multiple of 16 above the
largest ground-truth disparity of the set.

Prints the table; ``--out DIR`` writes ``stereo.json``, ``stereo.md`` and, per method,
``stereo_<method>.png`` (of the set's first pair): left image, ground truth, prediction and
error map (errors clipped at ``--max-error`` px, black: no ground truth or no estimate).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import time
from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from eval import common
from sand_jax import sgm, stereo, visualize
from sand_jax.evaluation import baselines
from sand_jax.data import stereo_sets
from sand_jax.data.middlebury import MIDDLEBURY_DOFFS, middlebury_pairs
from sand_jax.geometry import disparity_correspondences

THRESHOLDS = (1.0, 2.0, 3.0, 4.0)
HEADERS = ["method", "all >1px", "all >2px", "all >3px", "all >4px", "all EPE", "density",
           "nonocc >1px", "nonocc >2px", "nonocc >3px", "nonocc >4px", "nonocc EPE"]
METHODS = ("wta", "sgm", "sgm-raw")
MIN_SIDE = 32  # OpenCV's matchers need a few block sizes of image


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.stereo",
        description="Stereo (WTA, SGM) with dense descriptors on rectified pairs vs OpenCV.",
    )
    common.add_model_arguments(p, baselines="StereoBM and StereoSGBM, as they come and filled")
    p.add_argument("--source", default=None, metavar="KIND:DIR",
                   help="kitti:DIR or middlebury:DIR (default: the bundled Middlebury motorcycle pair)")
    p.add_argument("--scale", type=float, default=None,
                   help="image resize factor (default 0.5 for the bundled pair, 1 for --source)")
    p.add_argument("--method", default="wta",
                   help=f"comma-separated, of {', '.join(METHODS)} (default wta)")
    add_sgm_arguments(p)
    p.add_argument("--max-disparity", type=int, default=0,
                   help="disparity levels D (0: from the ground truth, a multiple of 16)")
    p.add_argument("--subpixel", action="store_true", help="WTA: parabola sub-pixel refinement")
    p.add_argument("--lr-check", type=float, default=None, metavar="PX",
                   help="WTA: left-right consistency tolerance in px (default: no check)")
    p.add_argument("--bm-block", type=int, default=9, help="StereoBM block size (odd)")
    p.add_argument("--sgbm-block", type=int, default=5, help="StereoSGBM block size (odd)")
    p.add_argument("--max-error", type=float, default=8.0, help="error map colour range (px)")
    p.add_argument("--out", default=None, help="write stereo.json/.md and PNGs here")
    return p


def add_sgm_arguments(p: argparse.ArgumentParser) -> None:
    """The SGM options shared with ``eval.disparity`` (defaults: :data:`sand_jax.sgm.DEFAULT_PARAMS`)."""
    d = sgm.DEFAULT_PARAMS
    g = p.add_argument_group("semi-global matching (--method sgm)")
    g.add_argument("--sgm-p1", type=float, default=d.p1,
                   help=f"penalty P1, in [0, --sgm-p2] (default {d.p1})")
    g.add_argument("--sgm-p2", type=float, default=d.p2,
                   help=f"penalty P2, in [--sgm-p1, {sgm.PENALTY_BOUND:g}] (default {d.p2})")
    g.add_argument("--sgm-directions", type=int, default=d.directions, choices=(4, 8),
                   help=f"paths (default {d.directions})")
    g.add_argument("--sgm-cbca", type=int, default=d.cbca_before,
                   help=f"cross-based aggregation iterations before SGM (default {d.cbca_before})")
    g.add_argument("--sgm-lr-check", action=argparse.BooleanOptionalAction, default=d.lr_check,
                   help="left-right check with MC-CNN's interpolation (default on)")
    g.add_argument("--sgm-cost", choices=sgm.COSTS, default=d.cost,
                   help="the matching cost: sand (the model's descriptors), sand+census (the images' "
                        "census transform as one more group beside them) or census (no descriptors); "
                        f"default {d.cost}")
    g.add_argument("--sgm-census-radius", type=int, default=d.census_radius,
                   help=f"census window radius r, a (2r+1)^2 - 1 bit transform (default {d.census_radius})")
    g.add_argument("--sgm-right-view", choices=sgm.RIGHT_VIEWS, default=d.right_view,
                   help="the check's right view: sgm (its own SGM, MC-CNN) or left (read from the left "
                        f"aggregated volume, StereoSGBM's check: faster, less accurate; default {d.right_view})")


def parse_methods(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if not methods or bad:
        raise common.EvalError(f"--method {text!r}: expected a comma-separated list of {', '.join(METHODS)}")
    return list(dict.fromkeys(methods))


def sgm_params(args: argparse.Namespace) -> sgm.SGMParams:
    try:
        return dataclasses.replace(sgm.DEFAULT_PARAMS, p1=args.sgm_p1, p2=args.sgm_p2,
                                   directions=args.sgm_directions, cbca_before=args.sgm_cbca,
                                   lr_check=args.sgm_lr_check, right_view=args.sgm_right_view,
                                   cost=args.sgm_cost, census_radius=args.sgm_census_radius)
    except ValueError as e:
        raise common.EvalError(str(e)) from None


def method_name(method: str, params: sgm.SGMParams) -> str:
    """A row's method: ``WTA``, ``SGM``, ``SGM (no refinement)``, with the cost where it is not
    the descriptors' alone (``SGM (sand+census)``)."""
    if method == "wta":
        return "WTA"
    notes = ([] if params.cost == "sand" else [params.cost]) + ([] if method == "sgm" else ["no refinement"])
    return "SGM" + (f" ({', '.join(notes)})" if notes else "")


def raw_params(params: sgm.SGMParams) -> sgm.SGMParams:
    """SGM alone: no left-right check, subpixel, median or bilateral filter."""
    return dataclasses.replace(params, lr_check=False, subpixel=False, median=0, blur_sigma=0.0)


def _area_downsample(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if x.shape == hw:
        return x.astype(np.float64)
    return cv2.resize(x.astype(np.float64), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def middlebury_ground_truth(scale: float):
    """``(left, right, disparity, nonocc)`` at ``scale``: float32 images (as the Middlebury
    records), disparity ``(H, W)`` with NaN where invalid, and the non-occluded mask."""
    import skimage.data

    record = middlebury_pairs(scale=scale, n_positives=1)[0]  # the exact evaluated images
    left, right = record.image1, record.image2
    _, _, disparity = skimage.data.stereo_motorcycle()
    h, w = disparity.shape
    hw = left.shape[:2]
    valid = np.isfinite(disparity) & (disparity > 0)
    visible = disparity_correspondences(
        disparity, occlusion_radius=1, depth_tolerance=0.03, disparity_offset=MIDDLEBURY_DOFFS
    )
    nonocc = np.zeros((h, w), bool)
    nonocc[visible[:, 1].astype(int), visible[:, 0].astype(int)] = True
    cover = _area_downsample(valid.astype(np.float64), hw)
    total = _area_downsample(np.where(valid, disparity, 0.0), hw)
    ok = cover > 1 - 1e-6
    gt = np.where(ok, total / np.maximum(cover, 1e-12), np.nan) * (hw[1] / w)
    nonocc_small = ok & (_area_downsample(nonocc.astype(np.float64), hw) > 1 - 1e-6)
    return left, right, gt.astype(np.float32), nonocc_small


# ------------------------------------------------------------------------------ data sets


@dataclasses.dataclass
class StereoSet:
    """The pairs to score: a description, the pair names, the largest ground-truth disparity,
    the first pair's size, and a loader yielding :class:`~sand_jax.data.stereo_sets.StereoPair`."""

    description: str
    names: list[str]
    d_max: float
    first_hw: tuple[int, int]
    min_hw: tuple[int, int]
    load: object  # () -> Iterator[StereoPair]

    def pairs(self) -> Iterator[stereo_sets.StereoPair]:
        return self.load()


def open_set(source: str | None, scale: float | None) -> StereoSet:
    """The bundled Middlebury pair, or every pair of ``source`` read and checked once (a
    :class:`DataError` for the first bad file, before anything is computed)."""
    if source is None:
        scale = 0.5 if scale is None else scale
        if not 0 < scale <= 1:
            raise common.EvalError(f"--scale must be in (0, 1], got {scale}")
        left, right, gt, nonocc = middlebury_ground_truth(scale)
        pair = stereo_sets.StereoPair("motorcycle", left, right, gt, nonocc)
        return StereoSet(f"Middlebury motorcycle {gt.shape[0]}x{gt.shape[1]} (scale {scale:g})", ["motorcycle"],
                         float(np.nanmax(gt)), gt.shape, gt.shape, lambda: iter([pair]))
    scale = 1.0 if scale is None else scale
    if not 0 < scale <= 1:
        raise common.EvalError(f"--scale must be in (0, 1], got {scale}")
    files = stereo_sets.list_pairs(source)
    d_max, first, smallest = 0.0, None, None
    for f in files:  # every file decoded once: bad data stops here, before any output
        pair = stereo_sets.read_pair(f, scale=scale)
        if np.isfinite(pair.disparity).any():
            d_max = max(d_max, float(np.nanmax(pair.disparity)))
        hw = pair.disparity.shape
        first = first or hw
        smallest = hw if smallest is None else (min(smallest[0], hw[0]), min(smallest[1], hw[1]))
    if d_max <= 0:
        raise common.EvalError(f"--source {source}: no pair has any valid ground-truth disparity")
    return StereoSet(f"{source} ({len(files)} pairs, scale {scale:g})", [f.name for f in files], d_max, first,
                     smallest, lambda: (stereo_sets.read_pair(f, scale=scale) for f in files))


def check_size(hw: tuple[int, int], n_cv: int, block: int, what: str) -> None:
    """Refuses images too small for OpenCV's matchers at ``n_cv`` disparities (one line)."""
    if min(hw) < MIN_SIDE or hw[1] <= n_cv + 2 * block:
        raise common.EvalError(f"{what}: images of {hw[0]}x{hw[1]} px are too small for {n_cv} disparity levels "
                               f"(need at least {MIN_SIDE} px a side and a width above D + 2 x block); "
                               "use a larger --scale")


# ------------------------------------------------------------------------------- scoring


class Pooled:
    """Bad-pixel, D1, EPE and density counts over the pixels of every pair added."""

    def __init__(self, thresholds: Sequence[float] = THRESHOLDS) -> None:
        self.thresholds = tuple(thresholds)
        self.counts = {name: np.zeros(len(self.thresholds) + 4) for name in ("all", "nonocc")}

    def add(self, pred: np.ndarray, valid: np.ndarray | None, gt: np.ndarray, nonocc: np.ndarray) -> None:
        pred = np.asarray(pred, np.float64)
        gt = np.asarray(gt, np.float64)
        pv = np.isfinite(pred) if valid is None else (np.asarray(valid, bool) & np.isfinite(pred))
        for name, mask in (("all", np.isfinite(gt)), ("nonocc", np.asarray(nonocc, bool) & np.isfinite(gt))):
            err = np.where(pv, np.abs(pred - np.where(mask, gt, 0.0)), np.inf)[mask]
            g = gt[mask]
            c = self.counts[name]
            c[: len(self.thresholds)] += [(err > t).sum() for t in self.thresholds]
            c[-4] += ((err > 3.0) & (err > 0.05 * g)).sum()  # D1
            c[-3] += mask.sum()
            ok = np.isfinite(err)
            c[-2] += ok.sum()
            c[-1] += err[ok].sum()

    def scores(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, c in self.counts.items():
            n, n_pred, err_sum = c[-3], c[-2], c[-1]
            s = {f"bad_{t:g}": float(100.0 * k / n) if n else math.nan for t, k in zip(self.thresholds, c)}
            s["d1"] = float(100.0 * c[-4] / n) if n else math.nan
            s["epe"] = float(err_sum / n_pred) if n_pred else math.nan
            s["density"] = float(100.0 * n_pred / n) if n else math.nan
            out[name] = s
        return out


def _panel(left, gt, pred, valid, d_max, max_error, label) -> np.ndarray:
    err = np.abs(pred - gt)
    ok = valid & np.isfinite(gt)
    tiles = [
        visualize.labelled(left, "left image"),
        visualize.labelled(visualize.colorize(gt, vmax=d_max), "ground truth"),
        visualize.labelled(visualize.colorize(pred, vmax=d_max, valid=valid), f"{label}: disparity"),
        visualize.labelled(visualize.colorize(err, vmax=max_error, valid=ok,
                                              colormap=cv2.COLORMAP_INFERNO),
                           f"|error| (0-{max_error:g} px)"),
    ]
    return visualize.mosaic(tiles, columns=2)


def feature_methods(methods: Sequence[str], label: str, f1, f2, left, right, *, n_disp: int,
                    group_sizes, params: sgm.SGMParams, subpixel: bool = False,
                    lr_check: float | None = None) -> Iterator[tuple[str, np.ndarray, np.ndarray, float]]:
    """``(row label, disparity, valid, seconds)`` of each method on one pair's features. The WTA
    row is the model's label; SGM rows add ``: SGM`` (and the cost where it is not the
    descriptors' alone, e.g. ``: SGM (sand+census)``)."""
    for method in methods:
        t0 = time.perf_counter()
        if method == "wta":
            r = stereo.wta_disparity(f1, f2, max_disparity=n_disp, subpixel=subpixel, lr_threshold=lr_check)
            yield label, r.disparity, r.valid, time.perf_counter() - t0
        else:
            p = params if method == "sgm" else raw_params(params)
            r = sgm.match(f1, f2, left, right, max_disparity=n_disp, group_sizes=group_sizes, params=p)
            yield f"{label}: {method_name(method, params)}", r.disparity, r.valid, time.perf_counter() - t0


def opencv_methods(left, right, *, n_cv: int, bm_block: int, sgbm_block: int) -> Iterator[tuple[str, np.ndarray, np.ndarray, float]]:
    """StereoBM and StereoSGBM as they come and filled (KITTI's background interpolation)."""
    for label, fn, block in (("StereoBM", baselines.stereo_bm, bm_block),
                             ("StereoSGBM", baselines.stereo_sgbm, sgbm_block)):
        t0 = time.perf_counter()
        r = fn(left, right, num_disparities=n_cv, block_size=block)
        seconds = time.perf_counter() - t0
        yield label, r.disparity, r.valid, seconds
        filled = baselines.fill_background(r.disparity, r.valid)
        yield f"{label}, filled", filled, np.isfinite(filled), seconds


@common.cli("eval.stereo")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_model_args(args.models)  # the MODEL strings first: nothing slow before them
    common.check_out(args.out)
    methods = parse_methods(args.method)
    if args.lr_check is not None and args.lr_check < 0:
        raise common.EvalError(f"--lr-check must be >= 0, got {args.lr_check}")
    for name in ("bm_block", "sgbm_block"):
        v = getattr(args, name)
        if v < 1 or v % 2 == 0:
            raise common.EvalError(f"--{name.replace('_', '-')} must be a positive odd number, got {v}")
    if args.max_disparity < 0:
        raise common.EvalError(f"--max-disparity must be >= 0, got {args.max_disparity}")
    params = sgm_params(args)
    data = open_set(args.source, args.scale)
    n_disp = args.max_disparity or 16 * int(math.ceil((data.d_max + 1) / 16))
    n_cv = 16 * int(math.ceil(n_disp / 16))  # OpenCV needs a multiple of 16
    if args.baselines:
        check_size(data.min_hw, n_cv, max(args.bm_block, args.sgbm_block), data.description)
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []

    pooled: dict[str, Pooled] = {}
    timings: dict[str, float] = {}
    first: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    per_pair: dict[str, dict] = {}
    first_pair = None
    gt_pixels = nonocc_pixels = 0
    for pair in data.pairs():
        first_pair = first_pair or pair
        gt_pixels += int(np.isfinite(pair.disparity).sum())
        nonocc_pixels += int(pair.nonocc.sum())
        rows = []
        for m in models + extra:
            t0 = time.perf_counter()
            f1, f2 = common.dense(m, pair.left), common.dense(m, pair.right)
            t_feat = time.perf_counter() - t0
            rows += [(label, d, v, s + t_feat) for label, d, v, s in feature_methods(
                methods, m.label, f1, f2, pair.left, pair.right, n_disp=n_disp, group_sizes=m.group_sizes,
                params=params, subpixel=args.subpixel, lr_check=args.lr_check)]
        if args.baselines:
            rows += list(opencv_methods(pair.left, pair.right, n_cv=n_cv, bm_block=args.bm_block,
                                        sgbm_block=args.sgbm_block))
        for label, disparity, valid, seconds in rows:
            pooled.setdefault(label, Pooled()).add(disparity, valid, pair.disparity, pair.nonocc)
            timings[label] = timings.get(label, 0.0) + seconds
            if pair is first_pair:
                first[label] = (disparity, valid)
            if len(data.names) > 1:
                one = Pooled()
                one.add(disparity, valid, pair.disparity, pair.nonocc)
                per_pair.setdefault(pair.name, {})[label] = one.scores()

    rows_out, scores = [], {}
    f = lambda v: common.fmt(v, 2)  # noqa: E731
    for label, acc in pooled.items():
        s = acc.scores()
        scores[label] = {**s, "seconds": timings[label]}
        a, n = s["all"], s["nonocc"]
        rows_out.append([label] + [f(a[f"bad_{t:g}"]) for t in THRESHOLDS] + [f(a["epe"]), f(a["density"])]
                        + [f(n[f"bad_{t:g}"]) for t in THRESHOLDS] + [f(n["epe"])])
    how = []
    if "wta" in methods:
        how.append("WTA" + (", sub-pixel" if args.subpixel else "") +
                   (f", LR check {args.lr_check:g} px" if args.lr_check is not None else ""))
    if "sgm" in methods or "sgm-raw" in methods:
        how.append(f"SGM P1 {params.p1:g} P2 {params.p2:g}, {params.directions} paths")
    title = (f"stereo on {data.description}, {' and '.join(how)} over D = {n_disp} levels; "
             f"OpenCV with {n_cv} disparities; bad-pixel rates and density in %")
    print(title)
    print(common.text_table(HEADERS, rows_out))
    h, w = data.first_hw
    results = {"models": common.model_info(models + extra), "source": args.source or "skimage motorcycle",
               "pairs": data.names, "image_hw": [h, w], "max_disparity": n_disp, "opencv_disparities": n_cv,
               "method": methods, "subpixel": args.subpixel, "lr_check": args.lr_check,
               "sgm_params": dataclasses.asdict(params), "gt_pixels": gt_pixels,
               "nonocc_pixels": nonocc_pixels, "methods": scores}
    if per_pair:
        results["per_pair"] = per_pair
    md = ["# Stereo", "", title, "", common.markdown_table(HEADERS, rows_out), ""]
    written = common.write_outputs(args.out, "stereo", results, "\n".join(md))
    if args.out:
        for label, (pred, valid) in first.items():
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
            path = os.path.join(args.out, f"stereo_{safe}.png")
            visualize.save_png(path, _panel(first_pair.left, first_pair.disparity, pred, valid, float(n_disp),
                                            args.max_error, label))
            written.append(path)
    common.report_written(written)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
