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

Prints the tables; ``--out DIR`` writes ``matching.json``, ``matching.md`` and
``matching_pck.png`` (PCK curves).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence

from eval import common
from eval.distances import baseline_methods
from sand_jax import evaluation, metrics, visualize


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
    p.add_argument("--out", default=None, help="write matching.json/.md and matching_pck.png here")
    common.add_data_arguments(p)
    return p


def _pct(values) -> list[str]:
    return [common.fmt(float(v), 1) for v in values]


@common.cli("eval.matching")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_out(args.out)
    common.positive_int("--max-queries", args.max_queries)
    common.positive_int("--keypoints", args.keypoints)
    if not args.radius >= 0:
        raise common.EvalError(f"--radius must be >= 0, got {args.radius}")
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []
    methods = [m.method() for m in models + extra] + (baseline_methods(args) if args.baselines else [])
    sets = common.heldout_records(args)

    t = list(metrics.PCK_THRESHOLDS)
    results: dict = {"models": common.model_info(models + extra), "dense": {}, "keypoints": {},
                     "settings": {"radius": args.radius, "max_queries": args.max_queries,
                                  "keypoints": args.keypoints, "seed": args.seed}}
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
