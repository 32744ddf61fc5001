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
   (:func:`sand_jax.evaluation.metrics.homography_corner_error`; the true one is fitted exactly to the
   record's correspondences, :func:`sand_jax.evaluation.keypoint_matching.fit_homography`): the share of
   pairs under 1, 3 and 5 px, as HPatches reports it (:func:`estimate_homographies`).

4. HPatches sequences and a user's pairs (``--source hpatches:DIR``, ``--source pairs:FILE``,
   :mod:`sand_jax.data.hpatches`): every pair ``1 -> k`` (or every listed pair) with its known
   homography, keypoints of each image (``--detector``, ``--keypoints`` per image, the same
   for every method), mutual nearest neighbours, MMA at 1..10 px, homography accuracy at
   1/3/5 px (mean corner error of the RANSAC estimate, ``--ransac-threshold`` px) and matches
   per pair, for illumination (``i_``), viewpoint (``v_``) sequences and overall; the curves in
   ``mma.png``.
5. Robustness sweeps (``--sweep rotation,scale,illumination,viewpoint``,
   :mod:`sand_jax.evaluation.sweeps`): pairs of the held-out photos (``--photos``) under one
   controlled change of growing strength; per step dense NN PCK@3 (whole second image, as in 1)
   and keypoint MMA@3 (as in 2, under the step's homography); ``sweeps.json``, ``sweeps.md`` and
   ``sweep_<name>.png``.

Baselines: ORB, SIFT at ``--sift-size`` and raw patches; ``--sift-sizes 3,5,8,12`` puts SIFT
and RootSIFT (:class:`sand_jax.evaluation.baselines.RootSIFT`) at each size in every table
instead, with a table of the best size per set. The HPatches, pairs and sweep tables always
show RootSIFT beside SIFT (at ``--sift-size`` unless ``--sift-sizes``).

Prints the tables; ``--out DIR`` writes ``matching.json``, ``matching.md`` and
``matching_pck.png`` (PCK curves), and the files of 4 and 5. Every bad input (a flag, a file
of a source, an image) ends the program with one line on stderr and exit status 2 before
anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from eval import common
from eval.distances import baseline_methods
from sand_jax import evaluation, matching, visualize
from sand_jax.evaluation import metrics
from sand_jax.data import hpatches
from sand_jax.data.formats import read_image
from sand_jax.data.photos import HELDOUT_PHOTOS, load_photo
from sand_jax.data.record import DataError, PairRecord
from sand_jax.evaluation.eval_points import Method
from sand_jax.models import Model
from sand_jax.evaluation import baselines, sweeps
from sand_jax.evaluation.keypoint_matching import (
    DETECTORS,
    PairScore,
    detect_keypoints,
    homography_matching,
    summarize_scores,
)
from sand_jax.evaluation.keypoint_matching import fit_homography

MATCHERS = ("mnn", "smnn")
HOMOGRAPHY_SOURCES = ("hpatches:", "pairs:")  # --source kinds read here, not by sand_jax.data.sources
KP_MMA = (1, 2, 3, 5, 10)  # the MMA columns of the keypoint tables (the JSON holds 1..10)
USE_MATPLOTLIB = True  # curves with matplotlib where it is installed, else OpenCV's drawing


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
    common.add_descriptor_baseline_arguments(p)
    p.add_argument("--sift-sizes", default=None, metavar="S,S,...",
                   help="SIFT and RootSIFT rows at each of these keypoint diameters (e.g. 3,5,8,12) "
                        "instead of SIFT at --sift-size, and a table of the best size per set")
    p.add_argument("--detector", choices=DETECTORS, default="shi-tomasi",
                   help="keypoints of the keypoint-matching tables, the same for every method "
                        "(default shi-tomasi: cv2.goodFeaturesToTrack)")
    p.add_argument("--sweep", action="append", default=None, metavar="NAME[,NAME...]",
                   help="robustness curves on the held-out photos: "
                        f"{', '.join(sweeps.SWEEPS)} (comma-separated or repeated)")
    p.add_argument("--orb-keypoints", type=int, default=1000,
                   help="ORB keypoints per image for homography estimation (default 1000)")
    p.add_argument("--matcher", choices=MATCHERS, default="mnn",
                   help="matcher of homography estimation (default mnn: mutual nearest neighbours)")
    p.add_argument("--ratio", type=float, default=0.9, help="ratio threshold of --matcher smnn (default 0.9)")
    p.add_argument("--ransac-threshold", type=float, default=3.0,
                   help="RANSAC inlier threshold of homography estimation, px (default 3)")
    p.add_argument("--out", default=None,
                   help="write matching.json/.md and matching_pck.png here (and mma.png, sweeps.json/.md, sweep_*.png)")
    common.add_data_arguments(p)
    for action in p._actions:  # the held-out data group's --source: say what else it takes here
        if action.dest == "source":
            action.help = ("hpatches:DIR (HPatches sequences; or hpatches:root=DIR), pairs:FILE (a list of "
                           "'image1 image2 H...' lines; or pairs:file=FILE), or a data source of "
                           "sand_jax.data.sources as NAME:key=value,... (e.g. kitti:root=/data/kitti,"
                           "sequences=08), scored like the held-out sets; repeatable")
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
    (:func:`sand_jax.evaluation.metrics.homography_corner_error`; ``inf`` without an estimate).

    Args:
      method: a :class:`~sand_jax.evaluation.eval_points.Method` (``describe(image, points (M, 2))``).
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


# ------------------------------------------------------------------------- method rows


@dataclasses.dataclass(frozen=True)
class Named:
    """A method under another row name (``SIFT@3``): the same descriptors."""

    method: Any
    name: str

    @property
    def binary(self) -> bool:
        return self.method.binary

    def describe(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.method.describe(image, points)

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.method.dense(image)


class LastImages:
    """``dense_fn`` remembering its ``size`` most recently used results by the image object (``is``): a
    network's map of a view is computed once where several scores describe that view (the
    sweeps' shared first view, dense and keypoint matching of one pair)."""

    def __init__(self, dense_fn: Callable[[np.ndarray], np.ndarray], size: int):
        self.dense_fn, self.size, self.entries = dense_fn, size, []

    def __call__(self, image: np.ndarray) -> np.ndarray:
        for i, (seen, out) in enumerate(self.entries):
            if seen is image:  # the most recently used first
                self.entries.insert(0, self.entries.pop(i))
                return out
        out = self.dense_fn(image)
        self.entries = [(image, out)] + self.entries[: self.size - 1]
        return out


def parse_sift_sizes(text: str | None) -> list[float] | None:
    """``'3,5,8,12'`` -> ``[3.0, 5.0, 8.0, 12.0]`` (None stays None); one-line error otherwise."""
    if text is None:
        return None
    try:
        sizes = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        sizes = []
    if not sizes or not all(math.isfinite(v) and v > 0 for v in sizes):
        raise common.EvalError(f"--sift-sizes {text!r}: expected comma-separated positive keypoint diameters, e.g. 3,5,8,12")
    return list(dict.fromkeys(sizes))


def parse_sweeps(values: Sequence[str] | None) -> list[str]:
    """``['rotation,scale', 'viewpoint']`` -> the sweep names in order, without repeats."""
    names = [n.strip() for v in values or () for n in v.split(",") if n.strip()]
    bad = [n for n in names if n not in sweeps.SWEEPS]
    if bad or (values and not names):
        raise common.EvalError(f"--sweep {','.join(values)!r}: expected names of {', '.join(sweeps.SWEEPS)}")
    return list(dict.fromkeys(names))


def sift_baselines(sizes: Sequence[float], *, rootsift: bool) -> list:
    """SIFT (and RootSIFT) at each size; rows named ``SIFT@s`` where there are several sizes."""
    several = len(sizes) > 1
    out = []
    for cls in (baselines.SIFT, baselines.RootSIFT) if rootsift else (baselines.SIFT,):
        for size in sizes:
            m = cls(size=size)
            out.append(Named(m, f"{m.name}@{size:g}") if several else m)
    return out


def baseline_rows(args: argparse.Namespace, sift_sizes: list[float] | None, *, rootsift: bool) -> list:
    """ORB, SIFT (and RootSIFT) at ``--sift-size`` or each of ``--sift-sizes``, raw patches.
    Without ``--sift-sizes`` and ``rootsift``: the rows of :func:`eval.distances.baseline_methods`."""
    base = baseline_methods(args)  # checks --patch-size and --sift-size
    if sift_sizes is None and not rootsift:
        return base
    orb, _, patches = base
    return [orb, *sift_baselines(sift_sizes or [args.sift_size], rootsift=True), patches]


def _model_rows(models: Sequence[Model], *, remember: int = 0) -> list:
    """The networks as methods; with ``remember``, each keeps its last maps (:class:`LastImages`)."""
    if not remember:
        return [common.method(m) for m in models]
    return [evaluation.DenseModel(LastImages(functools.partial(common.dense, m), remember), name=m.label) for m in models]


# ------------------------------------------------------------------------------- curves


@dataclasses.dataclass(frozen=True)
class Panel:
    """One plot: label -> ``(x, y)`` curves."""

    title: str
    xlabel: str
    ylabel: str
    series: dict[str, tuple[list[float], list[float]]]
    log2_x: bool = False


def save_curves(path: str, panels: Sequence[Panel]) -> None:
    """The panels side by side in one PNG: with matplotlib where it is installed (and
    :data:`USE_MATPLOTLIB`), else with :func:`sand_jax.visualize.line_plot` (OpenCV)."""
    try:
        if not USE_MATPLOTLIB:
            raise ImportError
        import matplotlib
    except ImportError:
        images = []
        for p in panels:
            series = {k: ([math.log2(v) for v in x] if p.log2_x else list(x), list(y)) for k, (x, y) in p.series.items()}
            images.append(visualize.line_plot(series, title=p.title, ylabel=p.ylabel, ylim=(0, 100),
                                              xlabel=f"log2 {p.xlabel}" if p.log2_x else p.xlabel))
        visualize.save_png(path, visualize.mosaic(images, columns=min(len(images), 3)))
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(panels), 3)
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    try:
        for ax, p in zip(axes.ravel(), panels):
            for label, (x, y) in p.series.items():
                ax.plot(x, y, marker="o", ms=3, lw=1.4, label=label)
            if p.log2_x:
                ticks = next(iter(p.series.values()))[0]
                ax.set_xscale("log", base=2)
                ax.set_xticks(ticks)
                ax.set_xticklabels([f"{t:.2g}" for t in ticks])
            ax.set_ylim(0, 102)  # a curve at 100 stays visible
            ax.set_title(p.title, fontsize=9)
            ax.set_xlabel(p.xlabel)
            ax.set_ylabel(p.ylabel)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
        for ax in axes.ravel()[len(panels):]:
            ax.axis("off")
        axes.ravel()[0].legend(fontsize=7)
        fig.tight_layout()
        common.write_atomically(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    finally:
        plt.close(fig)


# --------------------------------------------------------------- HPatches and pairs lists


def read_homography_sources(specs: Sequence[str]) -> dict[str, list[hpatches.PairFiles]]:
    """The pairs of every ``hpatches:`` / ``pairs:`` spec, read and checked (one-line error
    naming the flag and the file)."""
    out = {}
    for spec in specs:
        try:
            out[spec] = hpatches.list_pairs(spec)
        except DataError as e:
            raise common.EvalError(str(e) if str(e).startswith("--source") else f"--source {spec}: {e}") from None
    return out


def _keypoints(image: np.ndarray, args: argparse.Namespace) -> np.ndarray:
    return detect_keypoints(image, max_keypoints=args.keypoints, detector=args.detector)


def evaluate_homography_source(
    methods: Sequence[Any], files: Sequence[hpatches.PairFiles], args: argparse.Namespace,
    *, chunk: int = 6,
) -> dict[str, Any]:
    """Keypoint matching of every pair of one source under its known homography.

    The pairs that share a first image (an HPatches sequence) are scored together, the first
    image read, detected and described once (:func:`homography_matching`); ``chunk`` targets
    are held in memory at a time. Returns ``{'groups': {group: {'pairs', 'sequences'}},
    'methods': {name: {group: summary (summarize_scores)}}, 'pairs': {name: [per pair]}}`` with
    the groups ``illumination`` / ``viewpoint`` (those present) and ``overall``.
    """
    by_first: dict[tuple[str, str], list[hpatches.PairFiles]] = {}
    for f in files:
        by_first.setdefault((f.sequence, f.image1), []).append(f)
    scores: dict[str, list[tuple[hpatches.PairFiles, PairScore]]] = {m.name: [] for m in methods}
    for (_, path1), group in by_first.items():
        image1 = read_image(path1)
        k1 = _keypoints(image1, args)
        for start in range(0, len(group), chunk):
            part = group[start:start + chunk]
            targets = []
            for f in part:
                image2 = read_image(f.image2)
                targets.append((image2, _keypoints(image2, args), f.homography))
            for m in methods:
                got = homography_matching(m, image1, k1, targets, ransac_threshold=args.ransac_threshold)
                scores[m.name] += list(zip(part, got))
    groups = [g for g in ("illumination", "viewpoint") if any(f.group == g for f in files)]
    groups.append("overall")
    member = lambda f, g: g == "overall" or f.group == g  # noqa: E731
    out: dict[str, Any] = {"groups": {}, "methods": {}, "pairs": {}}
    for g in groups:
        chosen = [f for f in files if member(f, g)]
        out["groups"][g] = {"pairs": len(chosen), "sequences": len({f.sequence for f in chosen})}
    for name, got in scores.items():
        out["methods"][name] = {g: summarize_scores([s for f, s in got if member(f, g)]) for g in groups}
        out["pairs"][name] = [
            {"pair": f.name, "group": f.group, "matches": s.n_matches, "corner_error": s.corner_error,
             "mma": metrics.mean_matching_accuracy([s.errors]).tolist()}
            for f, s in got
        ]
    return out


def _kp_row(name: str, r: dict[str, Any]) -> list[str]:
    mma = dict(zip(r["mma_thresholds"], r["mma"]))
    return ([name] + _pct(mma[float(x)] for x in KP_MMA) + _pct(r["homography_accuracy"])
            + [common.fmt(r["mean_matches"], 1)])


KP_HEADERS = (["method"] + [f"MMA@{x}" for x in KP_MMA]
              + [f"H@{x:g}" for x in metrics.HOMOGRAPHY_THRESHOLDS] + ["matches"])


# ------------------------------------------------------------------------------- sweeps


def sweep_photos(args: argparse.Namespace) -> list[np.ndarray]:
    """The photos of the sweeps: ``--photos`` (held-out names or image files) or the held-out
    photos; training photos refused as everywhere in the evaluation."""
    chosen = [common._photo(p) for p in (args.photos or HELDOUT_PHOTOS)]
    return [load_photo(p) if isinstance(p, str) else p for p in chosen]


def run_sweep(
    kind: str, methods: Sequence[Any], photos: Sequence[np.ndarray], args: argparse.Namespace
) -> dict[str, Any]:
    """One sweep (:func:`sand_jax.evaluation.sweeps.sweep_pairs`): per step and method, dense NN
    PCK@3 over the whole second image (:func:`sand_jax.evaluation.dense_matching`, the same
    points for every method) and keypoint MMA@3 under the step's homography (the same keypoints
    for every method), pooled over the photos as in the held-out tables."""
    steps = sweeps.sweep_pairs(kind, photos, crop_hw=tuple(args.crop), n_points=args.points, seed=args.seed)
    result: dict[str, Any] = {
        "steps": [s.value for s in steps], "unit": sweeps.SWEEP_UNITS[kind],
        "homographies": [s.homography.tolist() for s in steps],
        "points": [[int(np.asarray(r.valid).sum()) for r in s.records] for s in steps],
        "methods": {m.name: {"pck3": [], "local_pck3": [], "mma3": [], "matches": []} for m in methods},
    }
    for step in steps:
        keypoints = [(_keypoints(r.image1, args), _keypoints(r.image2, args)) for r in step.records]
        for m in methods:
            dense = evaluation.score_dense_matching(m, step.records, radius=args.radius, thresholds=(3.0,),
                                              max_queries=args.max_queries, seed=args.seed)
            scores = []
            for r, (k1, k2) in zip(step.records, keypoints):
                scores += homography_matching(m, r.image1, k1, [(r.image2, k2, step.homography)],
                                              ransac_threshold=args.ransac_threshold)
            kp = summarize_scores(scores, mma_thresholds=(3.0,))
            row = result["methods"][m.name]
            row["pck3"].append(dense["global_pck"][0])
            row["local_pck3"].append(dense["local_pck"][0])
            row["mma3"].append(kp["mma"][0])
            row["matches"].append(kp["mean_matches"])
    return result


def _sweep_tables(kind: str, r: dict[str, Any], n_photos: int, args: argparse.Namespace) -> list[tuple[str, list[str], list[list[str]]]]:
    steps = [f"{v:.3g}" for v in r["steps"]]
    what = {"pck3": f"dense NN PCK@3 (%), whole second image, <= {args.max_queries} points per pair",
            "mma3": f"keypoint MMA@3 (%), <= {args.keypoints} {args.detector} keypoints per image, mutual NN"}
    out = []
    for key, text in what.items():
        title = f"{kind} sweep ({r['unit']}), {n_photos} photo(s) per step: {text}"
        rows = [[name] + _pct(v[key]) for name, v in r["methods"].items()]
        out.append((title, [kind] + steps, rows))
    return out


# -------------------------------------------------------------------------- best sizes


def best_size_rows(results: dict[str, Any], sizes: Sequence[float], pick: Callable[[dict], float]) -> list[list[str]]:
    """Rows ``SIFT`` / ``RootSIFT``: ``pick(result)`` at each size, the best marked ``*``, and
    the best size."""
    rows = []
    for family in ("SIFT", "RootSIFT"):
        values = [pick(results[f"{family}@{s:g}"]) for s in sizes]
        best = int(np.argmax(values))
        cells = [common.fmt(float(v), 1) + ("*" if i == best else "") for i, v in enumerate(values)]
        rows.append([family] + cells + [f"{sizes[best]:g}"])
    return rows


# --------------------------------------------------------------------------------- main


def _cli(main: Callable[..., int]) -> Callable[[Sequence[str] | None], int]:
    """:func:`eval.common.cli`, and any ``ValueError`` or ``OSError`` the evaluation meets
    (a library's refusal of an input, an unreadable file) as the same one line and exit 2."""
    inner = common.cli("eval.matching")(main)

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None) -> int:
        try:
            return inner(argv)
        except (ValueError, OSError) as e:
            message = " ".join(str(e).split()) or type(e).__name__
            print(f"python -m eval.matching: error: {message}", file=sys.stderr)
            return 2

    return wrapped


@_cli
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_model_args(args.models)  # the MODEL strings first: nothing slow before them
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
    sift_sizes = parse_sift_sizes(args.sift_sizes)
    sweep_names = parse_sweeps(args.sweep)
    # --source hpatches:/pairs: are read here; the rest go to the held-out sets as before.
    specs = args.source or []
    homography_specs = [s for s in specs if s.strip().startswith(HOMOGRAPHY_SOURCES)]
    args.source = [s for s in specs if s not in homography_specs] or None
    homography_sources = read_homography_sources(homography_specs)
    photos = sweep_photos(args) if sweep_names else []
    if sweep_names:
        common.positive_int("--points", args.points)
        if min(args.crop) < 16:
            raise common.EvalError(f"--crop must be at least 16 x 16, got {args.crop}")
    heldout = not (args.no_middlebury and args.no_homography and not args.source)
    if not heldout and not homography_sources and not sweep_names:
        raise common.EvalError("no held-out data selected (all sets were switched off)")
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []
    methods = [common.method(m) for m in models + extra] + (baseline_rows(args, sift_sizes, rootsift=False) if args.baselines else [])
    # The HPatches, pairs and sweep tables: RootSIFT beside SIFT. A sweep step's views are
    # described by dense and keypoint matching: each network remembers the step's maps.
    more_baselines = baseline_rows(args, sift_sizes, rootsift=True) if args.baselines else []
    pair_methods = _model_rows(models + extra) + more_baselines
    sweep_methods = _model_rows(models + extra, remember=2 * len(photos) + 1) + more_baselines
    sets = common.heldout_records(args) if heldout else {}

    t = list(metrics.PCK_THRESHOLDS)
    results: dict = {"models": common.model_info(models + extra), "dense": {}, "keypoints": {},
                     "homography_estimation": {},
                     "settings": {"radius": args.radius, "max_queries": args.max_queries,
                                  "keypoints": args.keypoints, "seed": args.seed,
                                  "orb_keypoints": args.orb_keypoints, "matcher": args.matcher,
                                  "ratio": args.ratio, "ransac_threshold": args.ransac_threshold}}
    if sift_sizes or args.detector != "shi-tomasi":
        results["settings"].update(sift_sizes=sift_sizes, detector=args.detector)
    md = ["# Matching accuracy", ""]
    curves: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    pck_headers = ["method"] + [f"global@{x:g}" for x in t] + [f"local@{x:g}" for x in t]
    best_tables: list[tuple[str, list[list[str]]]] = []
    for name, records in sets.items():
        start = time.perf_counter()
        rows, out = [], {}
        curves[name] = {}
        for m in methods:
            r = evaluation.score_dense_matching(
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
        if sift_sizes and args.baselines:
            best_tables.append((f"{name}, dense NN global PCK@3 (%)",
                                best_size_rows(out, sift_sizes, lambda r: r["global_pck"][t.index(3.0)])))

    if "homography" in sets:
        records = sets["homography"]
        start = time.perf_counter()
        keypoints = [
            (evaluation.detect_keypoints(r.image1, max_keypoints=args.keypoints, detector=args.detector),
             evaluation.detect_keypoints(r.image2, max_keypoints=args.keypoints, detector=args.detector))
            for r in records
        ]
        rows = []
        for m in methods:
            r = evaluation.score_keypoint_matching(m, records, keypoints=keypoints)
            results["keypoints"][m.name] = r
            rows.append(_kp_row(m.name, r))
        detector = "Shi-Tomasi corners" if args.detector == "shi-tomasi" else f"{args.detector} keypoints"
        title = (f"keypoint matching (%), homography: {len(records)} pairs, <= {args.keypoints} "
                 f"{detector} per image, mutual NN")
        print(title)
        print(common.text_table(KP_HEADERS, rows))
        print(f"({time.perf_counter() - start:.1f} s)\n")
        md += [f"## {title}", "", common.markdown_table(KP_HEADERS, rows), ""]
        if sift_sizes and args.baselines:
            best_tables.append(("homography, keypoint MMA@3 (%)",
                                best_size_rows(results["keypoints"], sift_sizes, lambda r: r["mma"][2])))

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

    mma_panels: list[Panel] = []
    if homography_sources:
        results["sources"] = {}
    for spec, files in homography_sources.items():
        start = time.perf_counter()
        r = evaluate_homography_source(pair_methods, files, args)
        results["sources"][spec] = r
        for group, size in r["groups"].items():
            rows = [_kp_row(name, v[group]) for name, v in r["methods"].items()]
            title = (f"{spec} {group}: {size['pairs']} pairs of {size['sequences']} sequence(s), <= "
                     f"{args.keypoints} {args.detector} keypoints per image, mutual NN; MMA (%), "
                     f"H@t: % of pairs whose RANSAC ({args.ransac_threshold:g} px) homography has mean "
                     "corner error <= t px; matches per pair")
            print(title)
            print(common.text_table(KP_HEADERS, rows))
            md += [f"## {title}", "", common.markdown_table(KP_HEADERS, rows), ""]
            mma_panels.append(Panel(f"{os.path.basename(os.path.normpath(spec.partition(':')[2])) or spec}: {group}",
                                    "threshold (px)", "MMA %",
                                    {name: (v[group]["mma_thresholds"], v[group]["mma"]) for name, v in r["methods"].items()}))
        print(f"({time.perf_counter() - start:.1f} s)\n")

    if best_tables:
        headers = ["baseline"] + [f"size {s:g}" for s in sift_sizes] + ["best size"]
        for what, rows in best_tables:
            title = f"SIFT and RootSIFT by keypoint diameter, {what}; * the best size"
            print(title)
            print(common.text_table(headers, rows) + "\n")
            md += [f"## {title}", "", common.markdown_table(headers, rows), ""]

    sweep_results: dict[str, Any] = {}
    sweep_md = ["# Robustness sweeps", ""]
    for kind in sweep_names:
        start = time.perf_counter()
        r = sweep_results[kind] = run_sweep(kind, sweep_methods, photos, args)
        for title, headers, rows in _sweep_tables(kind, r, len(photos), args):
            print(title)
            print(common.text_table(headers, rows))
            sweep_md += [f"## {title}", "", common.markdown_table(headers, rows), ""]
        print(f"({time.perf_counter() - start:.1f} s)\n")

    written = common.write_outputs(args.out, "matching", results, "\n".join(md)) if sets or homography_sources else []
    if args.out and sweep_names:
        written += common.write_outputs(args.out, "sweeps", {
            "models": results["models"], "photos": list(args.photos or HELDOUT_PHOTOS), "sweeps": sweep_results,
            "settings": {"crop": list(args.crop), "points": args.points, "max_queries": args.max_queries,
                         "keypoints": args.keypoints, "detector": args.detector, "seed": args.seed,
                         "radius": args.radius, "ransac_threshold": args.ransac_threshold}},
            "\n".join(sweep_md))
    if args.out:
        pictures: list[tuple[str, Callable[[str], None]]] = []
        if curves:
            plot = visualize.mosaic([
                visualize.line_plot(c, title=f"{name}: dense NN matching, whole image",
                                    xlabel="threshold (px)", ylabel="PCK %", ylim=(0, 100))
                for name, c in curves.items()
            ])
            pictures.append(("matching_pck.png", lambda path: visualize.save_png(path, plot)))
        if mma_panels:
            pictures.append(("mma.png", lambda path: save_curves(path, mma_panels)))
        for kind, r in sweep_results.items():
            panels = [Panel(f"{kind}: {label}", r["unit"], "%",
                            {name: (r["steps"], v[key]) for name, v in r["methods"].items()},
                            log2_x=kind == "scale")
                      for key, label in (("pck3", "dense NN PCK@3"), ("mma3", "keypoint MMA@3"))]
            pictures.append((f"sweep_{kind}.png", functools.partial(save_curves, panels=panels)))
        for file_name, draw in pictures:
            path = os.path.join(args.out, file_name)
            try:
                draw(path)
            except OSError as e:
                raise common.EvalError(f"cannot write {path}: {e}") from None
            written.append(path)
    common.report_written(written)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
