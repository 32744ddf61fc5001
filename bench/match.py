"""The sparse path's speed and its levers: ``python -m sand_jax match`` on a 640x480 pair, and
what the levers and SAND's own keypoints do to matching accuracy on the held-out photos.

``python -m bench.match [--model pretrained:32D-GL] [--runs 3] [--resolutions 1,0.5,0.25]
[--pairs-per-photo 5] [--keypoints 1000] [--accuracy-keypoints 500] [--no-accuracy]``

1. **Speed** (:func:`sand_jax.match.match_pair`, the command's pipeline without the file
   output): a 640x480 pair (skimage's ``rocket``, a training photo, resized, and its warp by a
   fixed homography), SIFT's keypoints, ``mnn``, a MAGSAC++ homography. Every variant is
   compiled by a warm-up call, then the variants take turns ``--runs`` times
   (:func:`bench._common.time_interleaved`, so load from other processes falls on all alike);
   the table gives the median wall time, each stage's (``features``, ``detect``, ``describe``,
   ``match``, ``model``; of the last run) and the ratio against the first variant (the
   full-resolution map), all measured in this invocation. Variants: the map at each
   ``--resolutions`` F (the image resized by F, the keypoints scaled into it: item 4's lever),
   and SAND's own keypoints (``--detector sand``) at F = 1.
2. **Accuracy** (skipped with ``--no-accuracy``): the held-out homography pairs
   (:func:`sand_jax.evaluation.protocol.homography_set`: chelsea and coffee, 240x320,
   ``--pairs-per-photo`` each, the evaluation's seed, ``--accuracy-keypoints`` per image),
   ground truth by
   :func:`sand_jax.evaluation.keypoint_matching.fit_homography`, matches by ``mnn``, scored by
   :func:`~sand_jax.evaluation.keypoint_matching.score_matches` and
   :func:`~sand_jax.evaluation.keypoint_matching.summarize_scores` (MMA at 1, 3, 5 px as
   D2-Net; homography accuracy at 3 px of the RANSAC estimate's mean corner error, as
   SuperPoint; matches per pair). Two tables: the detectors (SAND's own, SIFT's, ORB's,
   Shi-Tomasi) with SAND descriptors at F = 1 and SIFT's at the same keypoints beside, and
   the map's resolution F with Shi-Tomasi keypoints (the evaluation's own).

The times are of this machine under its present load (printed first); compare only ratios
from one invocation.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from bench._common import machine_line, print_table, time_interleaved
from sand_jax import match, models
from sand_jax.evaluation import baselines, protocol
from sand_jax.evaluation.keypoint_matching import fit_homography, score_matches, summarize_scores

TIMING_HW = (480, 640)
# A perspective warp of the kind the held-out pairs hold: some rotation, scale and tilt.
TIMING_H = np.array([[0.95, 0.08, 20.0], [-0.05, 1.0, 15.0], [1e-5, 2e-5, 1.0]])
DETECTORS = ("sand", "sift", "orb", "gftt")


def timing_pair() -> tuple[np.ndarray, np.ndarray]:
    """The 640x480 pair: ``rocket`` resized (``INTER_AREA``) and its warp by :data:`TIMING_H`."""
    import skimage.data

    a = cv2.resize(skimage.data.rocket(), (TIMING_HW[1], TIMING_HW[0]), interpolation=cv2.INTER_AREA)
    b = cv2.warpPerspective(a, TIMING_H, (TIMING_HW[1], TIMING_HW[0]), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
    return a.astype(np.float32) / 255, b.astype(np.float32) / 255


def speed(model: models.Model, resolutions: list[float], runs: int, keypoints: int) -> None:
    a, b = timing_pair()
    variants = {f"sift, F={r:g}": match.MatchOptions(detector="sift", keypoints=keypoints, resolution=r)
                for r in resolutions}
    variants["sand, F=1"] = match.MatchOptions(detector="sand", keypoints=keypoints)
    last: dict[str, match.PairMatches] = {}

    def call(name: str, options: match.MatchOptions):
        def fn():
            last[name] = match.match_pair(model, a, b, options)
        return fn

    start = time.perf_counter()
    times = time_interleaved({n: call(n, o) for n, o in variants.items()}, warmup=1, runs=runs)
    base = statistics.median(times[next(iter(variants))])
    header = ["variant", "map", "total s", "x base", "features s", "detect s", "describe s", "match s",
              "model s", "keypoints", "matches", "inliers"]
    rows = []
    for name in variants:
        r, total = last[name], statistics.median(times[name])
        sand = r.results[0]
        rows.append([name, f"{r.map_hw[0][1]}x{r.map_hw[0][0]}", f"{total:.2f}", f"{total / base:.2f}",
                     *(f"{r.seconds.get(k, 0.0):.2f}" for k in ("features", "detect", "describe", "match", "model")),
                     f"{r.keypoints1.shape[0]}/{r.keypoints2.shape[0]}", str(sand.points1.shape[0]),
                     str(int(sand.inliers.sum()))])
    print(f"\n## Speed: a {TIMING_HW[1]}x{TIMING_HW[0]} pair, median of {runs} interleaved runs "
          f"({time.perf_counter() - start:.0f} s with the warm-ups)\n")
    print_table(header, rows)


def _mnn_scores(d1, ok1, d2, ok2, k1, k2, h, hw, *, binary: bool):
    rows1, rows2 = np.flatnonzero(ok1), np.flatnonzero(ok2)
    if rows1.size == 0 or rows2.size == 0:
        return score_matches(np.zeros((0, 2)), np.zeros((0, 2)), h, hw)
    idx, _ = match.match_descriptors(d1[rows1], d2[rows2], "mnn", binary=binary)
    return score_matches(k1[rows1[idx[:, 0]]], k2[rows2[idx[:, 1]]], h, hw)


def _cells(summary: dict) -> list[str]:
    mma = dict(zip(summary["mma_thresholds"], summary["mma"]))
    ha = dict(zip(summary["homography_thresholds"], summary["homography_accuracy"]))
    return [f"{mma[1.0]:.1f}", f"{mma[3.0]:.1f}", f"{mma[5.0]:.1f}", f"{ha[3.0]:.0f}",
            f"{np.median(summary['corner_errors']):.2f}", f"{summary['mean_matches']:.0f}"]


def accuracy(model: models.Model, resolutions: list[float], pairs_per_photo: int, keypoints: int) -> None:
    start = time.perf_counter()
    records = protocol.homography_set(16, pairs_per_photo=pairs_per_photo)
    hw = records[0].image1.shape[:2]
    by_detector: dict[tuple[str, str], list] = {}
    by_resolution: dict[float, list] = {r: [] for r in resolutions}
    sift = baselines.SIFT()
    for rec in records:
        h = fit_homography(rec)
        images = (rec.image1, rec.image2)
        maps = {r: match.dense_maps(model, images, match.MatchOptions(resolution=r))
                for r in sorted(set(resolutions) | {1.0})}
        for det in DETECTORS:
            options = match.MatchOptions(detector=det, keypoints=keypoints)
            k1, k2 = (match.detect(im, d, options) for im, d in zip(images, maps[1.0]))
            d1, d2 = (match.describe_at(d, k, im.shape[:2]) for d, k, im in zip(maps[1.0], (k1, k2), images))
            ones1, ones2 = np.ones(len(k1), bool), np.ones(len(k2), bool)
            by_detector.setdefault((det, "SAND"), []).append(
                _mnn_scores(d1, ones1, d2, ones2, k1, k2, h, hw, binary=False))
            (v1, ok1), (v2, ok2) = sift.describe(rec.image1, k1), sift.describe(rec.image2, k2)
            by_detector.setdefault((det, "SIFT"), []).append(_mnn_scores(v1, ok1, v2, ok2, k1, k2, h, hw, binary=False))
            if det == "gftt":
                for r in resolutions:
                    e1, e2 = (match.describe_at(d, k, im.shape[:2]) for d, k, im in zip(maps[r], (k1, k2), images))
                    by_resolution[r].append(_mnn_scores(e1, ones1, e2, ones2, k1, k2, h, hw, binary=False))
    header = ["MMA@1 %", "MMA@3 %", "MMA@5 %", "H@3 px %", "median corner px", "matches"]
    print(f"\n## Detectors on the held-out photos: {len(records)} pairs of {hw[1]}x{hw[0]}, at most "
          f"{keypoints} keypoints per image, mnn ({time.perf_counter() - start:.0f} s)\n")
    print_table(["keypoints", "descriptor", *header],
                [[det, desc, *_cells(summarize_scores(s))] for (det, desc), s in by_detector.items()])
    print("\n## The map's resolution F (Shi-Tomasi keypoints, SAND descriptors)\n")
    print_table(["F", "map", *header],
                [[f"{r:g}", "x".join(map(str, match.map_hw(hw, r)[::-1])), *_cells(summarize_scores(s))]
                 for r, s in by_resolution.items()])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.match", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="pretrained:32D-GL", help=models.MODEL_HELP)
    ap.add_argument("--runs", type=int, default=3, help="timed runs per variant (default 3)")
    ap.add_argument("--resolutions", default="1,0.5,0.25", help="map scales F, the first the baseline")
    ap.add_argument("--pairs-per-photo", type=int, default=5, help="held-out pairs per photo (default 5)")
    ap.add_argument("--keypoints", type=int, default=1000, help="keypoints per image of the speed pair (default 1000)")
    ap.add_argument("--accuracy-keypoints", type=int, default=500,
                    help="keypoints per image of the held-out pairs (default 500, eval.matching's)")
    ap.add_argument("--no-accuracy", action="store_true", help="the speed table only")
    args = ap.parse_args(argv)
    try:
        resolutions = [float(r) for r in args.resolutions.split(",") if r.strip()]
    except ValueError:
        ap.error(f"--resolutions must be numbers in (0, 1], got {args.resolutions!r}")
    if not resolutions or not all(0 < r <= 1 for r in resolutions):
        ap.error(f"--resolutions must be numbers in (0, 1], got {args.resolutions!r}")
    if args.runs < 1 or args.pairs_per_photo < 1 or not all(
            1 <= k <= match.MAX_KEYPOINTS for k in (args.keypoints, args.accuracy_keypoints)):
        ap.error("--runs and --pairs-per-photo must be >= 1, --keypoints and --accuracy-keypoints 1..1000000")
    model = models.load_model_spec(args.model)
    print(f"# bench.match: {args.model}; {machine_line()}")
    speed(model, resolutions, args.runs, args.keypoints)
    if not args.no_accuracy:
        accuracy(model, resolutions, args.pairs_per_photo, args.accuracy_keypoints)
    return 0


if __name__ == "__main__":
    sys.exit(main())
