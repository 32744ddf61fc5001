"""Matching accuracy of dense descriptors against baselines on held-out pairs.

    python -m eval.matching RUN_OR_CHECKPOINT [MORE ...] [--out DIR] [options]

1. Dense nearest-neighbour matching (every held-out set): for each ground-truth point of image 1
   (at most ``--max-queries`` per pair, the same subset for every method), the nearest
   descriptor among all pixels of image 2 (``global``) and among the pixels within
   ``--radius`` px of the true match (``local``); PCK at 1, 2, 3, 5, 10 px.
   Baselines are computed *densely*, at every pixel of image 2 (ORB, SIFT at a fixed size and
   upright, raw colour patches), so every method searches the very same candidate pixels and
   reaches the same 1 px resolution as the network; ORB compares by Hamming distance.
2. Keypoint matching (homography pairs only): Shi-Tomasi corners (``cv2.goodFeaturesToTrack``,
   ``--keypoints`` per image, the same for every method), mutual nearest neighbours, mean
   matching accuracy at 1..10 px under the true homography, and homography accuracy: the
   percentage of pairs whose RANSAC homography (``cv2.findHomography``, 3 px) has a mean corner
   error <= 1, 3, 5 px.
3. Homography estimation through the matchers (homography pairs only), the pipeline a user
   replacing ORB or SIFT runs: ORB's oriented FAST keypoints (:func:`sand_jax.matching.detect_orb`,
   ``--orb-keypoints`` per image, the same for every method), each method's descriptors there,
   :func:`sand_jax.matching.match_mnn` (or ``--matcher smnn`` with ``--ratio``),
   ``cv2.findHomography`` with RANSAC (``--ransac-threshold`` px, OpenCV's RNG seeded 0 per pair)
   and the mean corner error of the estimate against the true homography
   (:func:`sand_jax.metrics.homography_corner_error`; the true one is fitted exactly to the
   record's correspondences, :func:`sand_jax.keypoint_matching.fit_homography`): the share of
   pairs under 1, 3 and 5 px, as HPatches reports it (:func:`estimate_homographies`).

Prints the tables; ``--out DIR`` writes ``matching.json``, ``matching.md`` and
``matching_pck.png`` (PCK curves).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from eval import common
from eval.distances import baseline_methods
from sand_jax import evaluation, matching, metrics, visualize
from sand_jax.data.record import PairRecord
from sand_jax.eval_points import Method
from sand_jax.keypoint_matching import fit_homography

MATCHERS = ("mnn", "smnn")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.matching",
        description="Dense NN matching PCK, keypoint MMA and homography accuracy on held-out pairs.",
    )
    common.add_model_arguments(p)
    p.add_argument("--radius", type=float, default=25.0, help="local search radius (px)")
    p.add_argument("--max-queries", type=int, default=1000,
                   help="ground-truth points matched per pair (default 1000)")
    p.add_argument("--keypoints", type=int, default=500, help="corners per image (default 500)")
    p.add_argument("--sift-size", type=float, default=5.0, help="SIFT keypoint diameter (px)")
    p.add_argument("--patch-size", type=int, default=7, help="raw patch side (odd, px)")
    p.add_argument("--orb-keypoints", type=int, default=1000,
                   help="ORB keypoints per image for homography estimation (default 1000)")
    p.add_argument("--matcher", choices=MATCHERS, default="mnn",
                   help="matcher of homography estimation (default mnn: mutual nearest neighbours)")
    p.add_argument("--ratio", type=float, default=0.9, help="ratio threshold of --matcher smnn (default 0.9)")
    p.add_argument("--ransac-threshold", type=float, default=3.0,
                   help="RANSAC inlier threshold of homography estimation, px (default 3)")
    p.add_argument("--out", default=None, help="write matching.json/.md and matching_pck.png here")
    common.add_data_arguments(p)
    return p


def _pct(values) -> list[str]:
    return [common.fmt(float(v), 1) for v in values]


def orb_keypoints(records: Sequence[PairRecord], max_keypoints: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """ORB's oriented FAST keypoints of both images of every record, ``(k1 (K1, 2), k2 (K2, 2))``
    float32 (x, y), strongest first: the keypoints every method describes."""
    out = []
    for r in records:
        pair = []
        for im in (np.asarray(r.image1), np.asarray(r.image2)):
            kps = matching.detect_orb(im, max_keypoints=max_keypoints)
            pts = matching.keypoint_array(kps)
            # Equal responses come in an order that varies with OpenCV's threads; RANSAC's
            # samples follow the match order, so the order is fixed here: response, then y, x.
            order = np.lexsort((pts[:, 0], pts[:, 1], -np.array([k.response for k in kps], np.float64)))
            pair.append(pts[order] if len(kps) else pts)
        out.append(tuple(pair))
    return out


def estimate_homographies(
    method: Method,
    records: Sequence[PairRecord],
    keypoints: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    matcher: str = "mnn",
    ratio: float = 0.9,
    ransac_threshold: float = 3.0,
    thresholds: Sequence[float] = metrics.HOMOGRAPHY_THRESHOLDS,
) -> dict[str, Any]:
    """Homographies estimated from a method's matches, scored by their mean corner error.

    Per record: the method's descriptors at ``keypoints`` (keypoints it cannot describe are
    dropped), :func:`sand_jax.matching.match_mnn` (``matcher='mnn'``) or
    :func:`~sand_jax.matching.match_smnn` with ``ratio``, Hamming distance for binary methods;
    ``cv2.findHomography`` (RANSAC, ``ransac_threshold`` px, OpenCV's RNG seeded 0 per pair, so
    that the result is reproducible) on at least 4 matches; the mean distance of the four image
    corners mapped by the estimate and by the true homography
    (:func:`sand_jax.metrics.homography_corner_error`; ``inf`` without an estimate).

    Args:
      method: a :class:`~sand_jax.eval_points.Method` (``describe(image, points (M, 2))``).
      records: homography-related records (their matches fit one homography exactly).
      keypoints: ``(k1 (K1, 2), k2 (K2, 2))`` per record, in image 1 and image 2.
      matcher: ``'mnn'`` or ``'smnn'``.
      ratio: the ratio test's threshold of ``'smnn'``, in ``(0, 1]``.
      ransac_threshold: RANSAC reprojection threshold in pixels, > 0.
      thresholds: ``(T,)`` corner-error thresholds in pixels.

    Returns:
      ``{'thresholds', 'accuracy' ((T,) % of pairs with corner error <= t), 'corner_errors'
      ((P,), px), 'median_corner_error', 'mean_matches', 'mean_inliers'}``.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"estimate_homographies: matcher must be one of {MATCHERS}, got {matcher!r}")
    if not 0 < ratio <= 1:
        raise ValueError(f"estimate_homographies: ratio must be in (0, 1], got {ratio}")
    if not ransac_threshold > 0:
        raise ValueError(f"estimate_homographies: ransac_threshold must be > 0, got {ransac_threshold}")
    if len(keypoints) != len(records) or not records:
        raise ValueError(f"estimate_homographies: need keypoints for each of >= 1 records, "
                         f"got {len(records)} records and {len(keypoints)} keypoint pairs")
    errors, matches, inliers = [], [], []
    for r, (k1, k2) in zip(records, keypoints):
        h_gt = fit_homography(r)
        im1, im2 = np.asarray(r.image1), np.asarray(r.image2)
        sides = []
        for im, k in ((im1, k1), (im2, k2)):
            k = np.asarray(k, np.float32).reshape(-1, 2)
            if not len(k):  # (not every describer accepts an empty set)
                sides.append((k, np.zeros((0, 1), np.uint8 if method.binary else np.float32)))
                continue
            v, ok = method.describe(im, k)
            sides.append((k[ok], np.asarray(v)[ok]))
        (p1, v1), (p2, v2) = sides
        if len(v1) and len(v2):
            if matcher == "mnn":
                _, idx = matching.match_mnn(v1, v2, binary=method.binary)
            else:
                _, idx = matching.match_smnn(v1, v2, ratio, binary=method.binary)
        else:
            idx = np.zeros((0, 2), np.int32)
        h_est, n_in = None, 0
        if len(idx) >= 4:
            cv2.setRNGSeed(0)
            h_est, mask = cv2.findHomography(p1[idx[:, 0]].astype(np.float64), p2[idx[:, 1]].astype(np.float64),
                                             cv2.RANSAC, float(ransac_threshold))
            n_in = 0 if mask is None else int(mask.sum())
        errors.append(metrics.homography_corner_error(h_est, h_gt, im1.shape[:2]))
        matches.append(len(idx))
        inliers.append(n_in)
    errors_arr = np.asarray(errors)
    return {
        "thresholds": [float(t) for t in thresholds],
        "accuracy": metrics.homography_accuracy(errors_arr, thresholds).tolist(),
        "corner_errors": [float(e) for e in errors_arr],
        "median_corner_error": float(np.median(errors_arr)),
        "mean_matches": float(np.mean(matches)),
        "mean_inliers": float(np.mean(inliers)),
    }


@common.cli("eval.matching")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_out(args.out)
    common.positive_int("--max-queries", args.max_queries)
    common.positive_int("--keypoints", args.keypoints)
    if not args.radius >= 0:
        raise common.EvalError(f"--radius must be >= 0, got {args.radius}")
    common.positive_int("--orb-keypoints", args.orb_keypoints)
    if not 0 < args.ratio <= 1:
        raise common.EvalError(f"--ratio must be in (0, 1], got {args.ratio}")
    if not args.ransac_threshold > 0:
        raise common.EvalError(f"--ransac-threshold must be > 0, got {args.ransac_threshold}")
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []
    methods = [m.method() for m in models + extra] + (baseline_methods(args) if args.baselines else [])
    sets = common.heldout_records(args)

    t = list(metrics.PCK_THRESHOLDS)
    results: dict = {"models": common.model_info(models + extra), "dense": {}, "keypoints": {},
                     "homography_estimation": {},
                     "settings": {"radius": args.radius, "max_queries": args.max_queries,
                                  "keypoints": args.keypoints, "seed": args.seed,
                                  "orb_keypoints": args.orb_keypoints, "matcher": args.matcher,
                                  "ratio": args.ratio, "ransac_threshold": args.ransac_threshold}}
    md = ["# Matching accuracy", ""]
    curves: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    pck_headers = ["method"] + [f"global@{x:g}" for x in t] + [f"local@{x:g}" for x in t]
    for name, records in sets.items():
        start = time.perf_counter()
        rows, out = [], {}
        curves[name] = {}
        for m in methods:
            r = evaluation.dense_matching(
                m, records, radius=args.radius, thresholds=t, max_queries=args.max_queries,
                seed=args.seed,
            )
            out[m.name] = r
            rows.append([m.name] + _pct(r["global_pck"]) + _pct(r["local_pck"]))
            curves[name][m.name] = (t, r["global_pck"])
        n = next(iter(out.values()))["n"]
        title = f"dense NN matching PCK (%), {name}: {len(records)} pairs, {n} points, local radius {args.radius:g} px"
        print(title)
        print(common.text_table(pck_headers, rows))
        print(f"({time.perf_counter() - start:.1f} s)\n")
        results["dense"][name] = out
        md += [f"## {title}", "", common.markdown_table(pck_headers, rows), ""]

    if "homography" in sets:
        records = sets["homography"]
        start = time.perf_counter()
        keypoints = [
            (evaluation.detect_keypoints(r.image1, max_keypoints=args.keypoints),
             evaluation.detect_keypoints(r.image2, max_keypoints=args.keypoints))
            for r in records
        ]
        kp_headers = (["method"] + [f"MMA@{x}" for x in (1, 2, 3, 5, 10)]
                      + [f"H@{x:g}" for x in metrics.HOMOGRAPHY_THRESHOLDS] + ["matches"])
        rows = []
        for m in methods:
            r = evaluation.keypoint_matching(m, records, keypoints=keypoints)
            results["keypoints"][m.name] = r
            mma = dict(zip(r["mma_thresholds"], r["mma"]))
            rows.append([m.name] + _pct(mma[float(x)] for x in (1, 2, 3, 5, 10))
                        + _pct(r["homography_accuracy"]) + [common.fmt(r["mean_matches"], 1)])
        title = (f"keypoint matching (%), homography: {len(records)} pairs, <= {args.keypoints} "
                 "Shi-Tomasi corners per image, mutual NN")
        print(title)
        print(common.text_table(kp_headers, rows))
        print(f"({time.perf_counter() - start:.1f} s)\n")
        md += [f"## {title}", "", common.markdown_table(kp_headers, rows), ""]

        start = time.perf_counter()
        orb = orb_keypoints(records, args.orb_keypoints)
        h_headers = (["method"] + [f"H@{x:g} (%)" for x in metrics.HOMOGRAPHY_THRESHOLDS]
                     + ["median corner err px", "matches", "RANSAC inliers"])
        rows = []
        for m in methods:
            r = estimate_homographies(m, records, orb, matcher=args.matcher, ratio=args.ratio,
                                      ransac_threshold=args.ransac_threshold)
            results["homography_estimation"][m.name] = r
            rows.append([m.name] + _pct(r["accuracy"]) + [common.fmt(r["median_corner_error"], 2),
                         common.fmt(r["mean_matches"], 1), common.fmt(r["mean_inliers"], 1)])
        matcher = "mutual NN" if args.matcher == "mnn" else f"smnn (ratio {args.ratio:g})"
        n_orb = np.mean([len(k) for pair in orb for k in pair])
        title = (f"homography estimation, homography: {len(records)} pairs, ORB keypoints (<= "
                 f"{args.orb_keypoints}, {n_orb:.0f} per image on average), sand_jax.matching {matcher}, "
                 f"RANSAC {args.ransac_threshold:g} px; share of pairs with mean corner error <= 1/3/5 px")
        print(title)
        print(common.text_table(h_headers, rows))
        print(f"({time.perf_counter() - start:.1f} s)\n")
        md += [f"## {title}", "", common.markdown_table(h_headers, rows), ""]

    written = common.write_outputs(args.out, "matching", results, "\n".join(md))
    if args.out:
        plot = visualize.mosaic([
            visualize.line_plot(c, title=f"{name}: dense NN matching, whole image",
                                xlabel="threshold (px)", ylabel="PCK %", ylim=(0, 100))
            for name, c in curves.items()
        ])
        path = os.path.join(args.out, "matching_pck.png")
        visualize.save_png(path, plot)
        written.append(path)
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
