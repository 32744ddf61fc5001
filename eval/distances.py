"""Paper table 1: descriptor distance distributions on held-out pairs.

    python -m eval.distances RUN_OR_CHECKPOINT [MORE ...] [--out DIR] [options]

One row per model argument (``G=runs/g L=runs/l GL=runs/gl`` compares mining strategies in one
command), then the random-init network of each descriptor size (``--no-random-init`` to skip)
and the ORB, SIFT and raw-patch baselines (``--no-baselines``), every row on the very same
positives and negatives: for each positive, ``--negatives`` global (0, inf) and local (0, 25 px)
negatives drawn once with the project's miner from a fixed key.

Columns: mu+ (mean positive distance), global AUC / mu-, local AUC / mu- (AUC: the percentage
of negatives farther than their own positive, ties 1/2). ORB distances are Hamming bits, so its
mu columns are NA (as in the paper). Distances of different descriptor types are not comparable
with each other; AUCs are.

Held-out sets (see ``--help``): the Middlebury motorcycle pair in both directions (half
resolution by default) and homography pairs of the held-out photos; ``--source`` adds any
named data source. Prints one table per set; ``--out DIR`` also writes ``distances.json`` and
``distances.md``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from eval import common
from sand_jax import evaluation
from sand_jax.evaluation import baselines
HEADERS = ["method", "D", "mining", "mu+", "global AUC", "global mu-", "local AUC", "local mu-"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.distances",
                                description="Table 1 of the SAND paper (distance distributions) on held-out pairs.")
    common.add_model_arguments(p)
    common.add_descriptor_baseline_arguments(p)
    p.add_argument("--negatives", type=int, default=10, help="negatives per positive and strategy")
    p.add_argument("--local-radius", type=float, default=25.0, help="local strategy radius (px)")
    p.add_argument("--out", default=None, help="write distances.json and distances.md here")
    common.add_data_arguments(p)
    return p


def baseline_methods(args: argparse.Namespace) -> list:
    if args.patch_size < 1 or args.patch_size % 2 == 0:
        raise common.EvalError(f"--patch-size must be a positive odd number, got {args.patch_size}")
    if args.sift_size <= 0:
        raise common.EvalError(f"--sift-size must be positive, got {args.sift_size}")
    return [baselines.ORB(), baselines.SIFT(size=args.sift_size), baselines.Patches(size=args.patch_size)]


def _row(label: str, dims: str, mining: str, r: dict) -> list[str]:
    f = common.fmt
    return [label, dims, mining, f(r["mu_pos"]), f(r["global_auc"], 2), f(r["global_mu_neg"]),
            f(r["local_auc"], 2), f(r["local_mu_neg"])]


@common.cli("eval.distances")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_model_args(args.models)  # the MODEL strings first: nothing slow before them
    common.check_out(args.out)
    common.positive_int("--negatives", args.negatives)
    if not args.local_radius > 1:
        raise common.EvalError(f"--local-radius must be above 1 px, got {args.local_radius}")
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if args.random_init else []
    base = baseline_methods(args) if args.baselines else []
    sets = common.heldout_records(args)

    methods: dict[str, object] = {}
    info: dict[str, tuple[str, str]] = {}
    for m in models + extra:
        methods[m.label] = common.method(m)
        info[m.label] = (str(m.n_dims), m.mining)
    for b in base:
        methods[b.name] = b
        info[b.name] = ({"ORB": "256b", "SIFT": "128"}.get(b.name, str(3 * args.patch_size**2)), "-")

    strategies = {"global": (0.0, float("inf")), "local": (0.0, float(args.local_radius))}
    results: dict = {"models": common.model_info(models + extra), "sets": {},
                     "settings": {"negatives": args.negatives, "strategies": strategies,
                                  "seed": args.seed, "points_per_pair": args.points,
                                  "sift_size": args.sift_size, "patch_size": args.patch_size}}
    md = ["# Descriptor distance distributions (paper table 1)", ""]
    for name, records in sets.items():
        start = time.perf_counter()
        table = evaluation.distance_table(
            methods, records, key=common.eval_key(args.seed), n_negatives=args.negatives,
            strategies=strategies,
        )
        rows = [_row(label, *info[label], r) for label, r in table.items()]
        n_pos = max(r["n_pos"] for r in table.values())
        h, w = records[0].image1.shape[:2]
        title = (f"{name}: {len(records)} pairs of {h}x{w}, {n_pos} positives, "
                 f"{args.negatives} negatives per positive and strategy")
        print(title)
        print(common.text_table(HEADERS, rows))
        print(f"({time.perf_counter() - start:.1f} s)\n")
        results["sets"][name] = {"pairs": len(records), "image_hw": [h, w], "rows": table}
        md += [f"## {title}", "", common.markdown_table(HEADERS, rows), ""]
    common.report_written(common.write_outputs(args.out, "distances", results, "\n".join(md)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
