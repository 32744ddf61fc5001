"""Pictures of trained features: feature images, distance histograms and PCK curves.

    python -m eval.visualize RUN_OR_CHECKPOINT [MORE ...] --out DIR [--image PATH ...] [options]

Writes into ``--out``:

* ``features_<model>.png``: each source image beside its features: 3-D features on the RGB
  cube, more dimensions reduced by a PCA fitted once on all the source images (so a colour
  means the same descriptor in every row), and for a hierarchical model one extra panel per
  channel group (its own PCA), as in figure 4 of the paper. Source images: ``--image`` files,
  else the Middlebury left image and the held-out photos (scaled to ``--max-side``).
* ``distances_<model>.png``: histograms of positive, global-negative and local-negative
  distances per held-out set (the distributions behind table 1).
* ``pck.png``: dense nearest-neighbour PCK curves (whole image and local window) of every model
  and, unless ``--no-baselines``, of ORB, SIFT and raw patches.
* ``curves.png``: learning curves of every model that is a training run with held-out scores
  in its ``metrics.jsonl`` (``--eval-every``): global and local AUC against the step on each
  held-out set and on pairs of the training source. ``--curves-only`` writes just this one
  (no network is run).

Prints the paths written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from eval import common
from eval.distances import baseline_methods
from sand_jax import evaluation, visualize
from sand_jax.evaluation import metrics
from sand_jax.data.formats import read_image
from sand_jax.data.middlebury import middlebury_pairs
from sand_jax.data.photos import load_photo
from sand_jax.models import Model, split_label


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.visualize",
        description="Feature images (PCA / per-group), distance histograms and PCK curves as PNGs.",
    )
    common.add_model_arguments(p, random_init=False, baselines="ORB, SIFT and raw patches to the PCK curves")
    p.add_argument("--out", required=True, help="folder for the PNGs (created)")
    p.add_argument("--image", action="append", default=None, metavar="PATH",
                   help="source image for the feature figure (repeatable)")
    p.add_argument("--max-side", type=int, default=384,
                   help="source images are shrunk to at most this many px on a side")
    p.add_argument("--negatives", type=int, default=10, help="negatives per positive and strategy")
    p.add_argument("--max-queries", type=int, default=300, help="points per pair for the PCK curves")
    p.add_argument("--radius", type=float, default=25.0, help="local radius (negatives and PCK)")
    common.add_descriptor_baseline_arguments(p)
    p.add_argument("--curves-only", action="store_true",
                   help="write only curves.png, the learning curves read from the runs' metrics.jsonl")
    common.add_data_arguments(p)
    return p


def _shrink(image: np.ndarray, max_side: int) -> np.ndarray:
    h, w = image.shape[:2]
    f = max_side / max(h, w)
    if f >= 1:
        return image
    return cv2.resize(image, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)


def source_images(args: argparse.Namespace) -> list[tuple[str, np.ndarray]]:
    if args.image:
        return [(os.path.basename(p), _shrink(read_image(p), args.max_side)) for p in args.image]
    out = []
    if not args.no_middlebury:
        left = middlebury_pairs(scale=1.0, n_positives=1)[0].image1
        out.append(("middlebury left", _shrink(left, args.max_side)))
    for p in args.photos or common.sand_jax_heldout():
        image = common._photo(p)
        if isinstance(image, str):
            name, image = image, load_photo(image)
        else:
            name = os.path.basename(p)
        out.append((name, _shrink(np.asarray(image), args.max_side)))
    if not out:
        raise common.EvalError("no source image: give --image or keep the default held-out images")
    return out


def feature_figure(model: Model, images: list[tuple[str, np.ndarray]]) -> np.ndarray:
    dense = [common.dense(model, im) for _, im in images]
    pca = None if model.n_dims <= 3 else visualize.fit_pca(dense)
    grouped = len(model.group_sizes) > 1
    if grouped:
        bounds = np.cumsum([0, *model.group_sizes])
        group_pcas = [
            None if b - a <= 3 else visualize.fit_pca([d[..., a:b] for d in dense])
            for a, b in zip(bounds[:-1], bounds[1:])
        ]
    tiles = []
    how = "RGB cube" if model.n_dims <= 3 else "PCA to 3D"
    for (name, image), d in zip(images, dense):
        row = [visualize.labelled(image, name),
               visualize.labelled(visualize.features_to_rgb(d, pca=pca), f"{model.label}: {model.n_dims}D, {how}")]
        if grouped:
            panels = visualize.group_panels(d, model.group_sizes, pcas=group_pcas)
            for g, (gname, size, panel) in enumerate(zip(model.group_names, model.group_sizes, panels)):
                row.append(visualize.labelled(panel, f"group {g + 1}: {gname} ({size} ch)"))
        tiles.extend(row)
    return visualize.mosaic(tiles, columns=len(tiles) // len(images))


CURVE_METRICS = {"global_auc": "global", "local_auc": "local"}


def read_curves(spec: str) -> dict[str, dict[str, tuple[list[int], list[float]]]]:
    """``{set: {metric: (steps, values)}}`` from the ``metrics.jsonl`` of the run a model
    argument names (the run, its ``checkpoints/`` folder or a step folder); ``{}`` if it has
    none. Non-finite values are left out (a curve never shows them)."""
    if spec.startswith(("random:", "init:")):
        return {}
    path = Path(spec)
    for folder in (path, path.parent, path.parent.parent):
        metrics_file = folder / "metrics.jsonl"
        if metrics_file.is_file():
            break
    else:
        return {}
    curves: dict[str, dict[str, tuple[list[int], list[float]]]] = {}
    try:
        lines = metrics_file.read_text().splitlines()
    except OSError as e:
        raise common.EvalError(f"cannot read {metrics_file}: {e}") from None
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            raise common.EvalError(f"{metrics_file}: line {number} is not JSON") from None
        for set_name, scores in (record.get("heldout") or {}).items():
            for metric in CURVE_METRICS:
                value = scores.get(metric)
                if isinstance(value, (int, float)) and math.isfinite(value):
                    steps, values = curves.setdefault(set_name, {}).setdefault(metric, ([], []))
                    steps.append(int(record["step"]))
                    values.append(float(value))
    return curves


def curve_figure(curves: dict[str, dict[str, dict[str, tuple[list[int], list[float]]]]]) -> np.ndarray:
    """One plot per held-out set: global and local AUC against the step, for each labelled run
    of ``curves = {label: read_curves(...)}``."""
    set_names = sorted({name for c in curves.values() for name in c})
    plots = []
    for name in set_names:
        series = {
            f"{label}: {short}": by_metric[metric]
            for label, c in curves.items() if name in c
            for metric, short in CURVE_METRICS.items()
            for by_metric in [c[name]] if metric in by_metric
        }
        plots.append(visualize.line_plot(series, title=f"{name}: AUC during training",
                                         xlabel="step", ylabel="AUC %"))
    return visualize.mosaic(plots, columns=min(3, len(plots)))


def _safe(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


@common.cli("eval.visualize")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_out(args.out)
    common.positive_int("--max-side", args.max_side)
    common.positive_int("--negatives", args.negatives)
    common.positive_int("--max-queries", args.max_queries)
    curves = {}
    for spec in args.models:
        label, path = split_label(spec)  # an empty LABEL is refused, not defaulted
        found = read_curves(path)
        if found:
            curves[label or Path(spec).name] = found
    if args.curves_only:
        if not curves:
            raise common.EvalError("--curves-only: none of the models is a run with held-out scores in metrics.jsonl")
        return _write_curves(args.out, curves)
    models = common.load_models(args.models)
    images = source_images(args)
    sets = common.heldout_records(args)
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise common.EvalError(f"cannot create --out {args.out}: {e}") from None
    written = []

    def save(name: str, image: np.ndarray) -> None:
        path = os.path.join(args.out, name)
        try:
            visualize.save_png(path, image)
        except OSError as e:
            raise common.EvalError(str(e)) from None
        written.append(path)

    strategies = {"global": (0.0, float("inf")), "local": (0.0, float(args.radius))}
    points = {name: evaluation.draw_points(common.eval_key(args.seed), recs, n_negatives=args.negatives,
                                           strategies=strategies)
              for name, recs in sets.items()}
    for m in models:
        save(f"features_{_safe(m.label)}.png", feature_figure(m, images))
        plots = []
        for name, recs in sets.items():
            d = evaluation.collect_distances(common.method(m), recs, points[name])
            samples = {"positive": d.positive[d.positive_valid]}
            for s in d.negative:
                samples[f"{s} neg."] = d.negative[s][d.negative_valid[s]]
            plots.append(visualize.histogram_plot(samples, title=f"{m.label} on {name}: distances"))
        save(f"distances_{_safe(m.label)}.png", visualize.mosaic(plots))

    methods = [common.method(m) for m in models] + (baseline_methods(args) if args.baselines else [])
    plots = []
    t = list(metrics.PCK_THRESHOLDS)
    for name, recs in sets.items():
        results = {m.name: evaluation.score_dense_matching(m, recs, radius=args.radius, thresholds=t,
                                                     max_queries=args.max_queries, seed=args.seed)
                   for m in methods}
        for scope, title in (("global", "over the whole image"), ("local", f"within {args.radius:g} px")):
            plots.append(visualize.line_plot(
                {k: (t, r[f"{scope}_pck"]) for k, r in results.items()},
                title=f"{name}: PCK, NN {title}", xlabel="threshold (px)", ylabel="PCK %",
                ylim=(0, 100),
            ))
    save("pck.png", visualize.mosaic(plots, columns=2))
    common.report_written(written)
    return _write_curves(args.out, curves) if curves else 0


def _write_curves(out: str, curves) -> int:
    path = os.path.join(out, "curves.png")
    try:
        os.makedirs(out, exist_ok=True)
        visualize.save_png(path, curve_figure(curves))
    except OSError as e:
        raise common.EvalError(f"cannot write {path}: {e}") from None
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
