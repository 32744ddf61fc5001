"""Winner-take-all stereo on the rectified Middlebury motorcycle pair (paper section 4).

    python -m eval.stereo RUN_OR_CHECKPOINT [MORE ...] [--scale 0.5] [--lr-check PX]
        [--subpixel] [--out DIR]

For each model, dense features of the left and right images are compared at every disparity
``delta in [0, D)``, cost ``||F1(x, y) - F2(x - delta, y)||``, and the cheapest wins
(:func:`sand_jax.stereo.wta_disparity`, optionally sub-pixel and with a left-right check). The
random-init network (``--no-random-init``) and OpenCV's StereoBM and StereoSGBM
(``--no-baselines``) run on the same pair with the same ``D``.

Ground truth: the bundled disparity, area-averaged to the evaluated size where every
contributing full-resolution pixel is valid, and scaled by the width ratio (the convention of
:mod:`sand_jax.data.middlebury`). Two masks: ``all`` valid ground truth, and ``nonocc``, which
drops pixels occluded in the right image (the z-buffer test the Middlebury records use).
Metrics: bad-pixel rates (error > 1, 2, 4 px, pixels without an estimate counted bad), EPE over
pixels with an estimate, and density (percentage of GT pixels with an estimate).
``D`` defaults to the smallest multiple of 16 above the largest ground-truth disparity.

Prints the table; ``--out DIR`` writes ``stereo.json``, ``stereo.md`` and, per method,
``stereo_<method>.png``: left image, ground truth, prediction and error map (errors clipped at
``--max-error`` px, black: no ground truth or no estimate).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import time
from collections.abc import Sequence

import cv2
import numpy as np

from eval import common
from sand_jax import baselines, metrics, stereo, visualize

HEADERS = ["method", "all >1px", "all >2px", "all >4px", "all EPE", "density",
           "nonocc >1px", "nonocc >2px", "nonocc >4px", "nonocc EPE"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.stereo",
        description="WTA stereo with dense descriptors on the Middlebury motorcycle pair vs OpenCV.",
    )
    common.add_model_arguments(p, rows=False)
    p.add_argument("--scale", type=float, default=0.5, help="image resize factor (default 0.5)")
    p.add_argument("--max-disparity", type=int, default=0,
                   help="disparity levels D (0: from the ground truth, a multiple of 16)")
    p.add_argument("--subpixel", action="store_true", help="parabola sub-pixel refinement")
    p.add_argument("--lr-check", type=float, default=None, metavar="PX",
                   help="left-right consistency tolerance in px (default: no check)")
    p.add_argument("--random-init", action=argparse.BooleanOptionalAction, default=True,
                   help="add the network with random weights (default on)")
    p.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                   help="add StereoBM and StereoSGBM (default on)")
    p.add_argument("--bm-block", type=int, default=9, help="StereoBM block size (odd)")
    p.add_argument("--sgbm-block", type=int, default=5, help="StereoSGBM block size (odd)")
    p.add_argument("--max-error", type=float, default=8.0, help="error map colour range (px)")
    p.add_argument("--out", default=None, help="write stereo.json/.md and PNGs here")
    return p


def _area_downsample(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if x.shape == hw:
        return x.astype(np.float64)
    return cv2.resize(x.astype(np.float64), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def middlebury_ground_truth(scale: float):
    """``(left, right, disparity, nonocc)`` at ``scale``: float32 images (as the Middlebury
    records), disparity ``(H, W)`` with NaN where invalid, and the non-occluded mask."""
    import skimage.data

    from sand_jax.data.middlebury import MIDDLEBURY_DOFFS, middlebury_pairs
    from sand_jax.geometry import disparity_correspondences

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


def _scores(pred: np.ndarray, valid: np.ndarray, gt: np.ndarray, nonocc: np.ndarray) -> dict:
    out = {}
    for name, mask in (("all", np.isfinite(gt)), ("nonocc", nonocc)):
        rates = metrics.bad_pixel_rates(pred, gt, gt_valid=mask, pred_valid=valid)
        epe, density = metrics.end_point_error(pred, gt, gt_valid=mask, pred_valid=valid)
        out[name] = {f"bad_{t:g}": float(r) for t, r in zip(metrics.BAD_PIXEL_THRESHOLDS, rates)}
        out[name].update(epe=epe, density=density)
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


@common.cli("eval.stereo")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_out(args.out)
    if not 0 < args.scale <= 1:
        raise common.EvalError(f"--scale must be in (0, 1], got {args.scale}")
    if args.lr_check is not None and args.lr_check < 0:
        raise common.EvalError(f"--lr-check must be >= 0, got {args.lr_check}")
    for name in ("bm_block", "sgbm_block"):
        v = getattr(args, name)
        if v < 1 or v % 2 == 0:
            raise common.EvalError(f"--{name.replace('_', '-')} must be a positive odd number, got {v}")
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []
    left, right, gt, nonocc = middlebury_ground_truth(args.scale)
    d_gt = float(np.nanmax(gt))
    n_disp = args.max_disparity or 16 * int(math.ceil((d_gt + 1) / 16))
    if n_disp < 1:
        raise common.EvalError(f"--max-disparity must be positive, got {n_disp}")
    n_cv = 16 * int(math.ceil(n_disp / 16))  # OpenCV needs a multiple of 16
    h, w = gt.shape

    predictions: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    timings: dict[str, float] = {}
    for m in models + extra:
        start = time.perf_counter()
        r = stereo.wta_disparity(m.dense(left), m.dense(right), max_disparity=n_disp,
                                 subpixel=args.subpixel, lr_threshold=args.lr_check)
        predictions[m.label] = (r.disparity, r.valid)
        timings[m.label] = time.perf_counter() - start
    if args.baselines:
        for label, fn, block in (("StereoBM", baselines.stereo_bm, args.bm_block),
                                 ("StereoSGBM", baselines.stereo_sgbm, args.sgbm_block)):
            start = time.perf_counter()
            r = fn(left, right, num_disparities=n_cv, block_size=block)
            predictions[label] = (r.disparity, r.valid)
            timings[label] = time.perf_counter() - start

    rows, scores = [], {}
    for label, (pred, valid) in predictions.items():
        s = _scores(pred, valid, gt, nonocc)
        scores[label] = {**s, "seconds": timings[label]}
        a, n = s["all"], s["nonocc"]
        f = lambda v: common.fmt(v, 2)  # noqa: E731
        rows.append([label, f(a["bad_1"]), f(a["bad_2"]), f(a["bad_4"]), f(a["epe"]), f(a["density"]),
                     f(n["bad_1"]), f(n["bad_2"]), f(n["bad_4"]), f(n["epe"])])
    wta = f"WTA over D = {n_disp} levels" + (", sub-pixel" if args.subpixel else "") + (
        f", LR check {args.lr_check:g} px" if args.lr_check is not None else "")
    title = (f"stereo on Middlebury motorcycle {h}x{w} (scale {args.scale:g}), {wta}; "
             f"OpenCV with {n_cv} disparities; bad-pixel rates and density in %")
    print(title)
    print(common.text_table(HEADERS, rows))
    results = {"models": common.model_info(models + extra), "image_hw": [h, w],
               "max_disparity": n_disp, "opencv_disparities": n_cv, "subpixel": args.subpixel,
               "lr_check": args.lr_check, "gt_pixels": int(np.isfinite(gt).sum()),
               "nonocc_pixels": int(nonocc.sum()), "methods": scores}
    md = ["# Stereo (winner-take-all)", "", title, "", common.markdown_table(HEADERS, rows), ""]
    written = common.write_outputs(args.out, "stereo", results, "\n".join(md))
    if args.out:
        for label, (pred, valid) in predictions.items():
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
            path = os.path.join(args.out, f"stereo_{safe}.png")
            visualize.save_png(path, _panel(left, gt, pred, valid, float(n_disp), args.max_error, label))
            written.append(path)
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
