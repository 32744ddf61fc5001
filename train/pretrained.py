"""``python -m train.pretrained RUN --name NAME [--step S] [--scores JSON ...] [--out DIR]``

Packs a ``train.main`` run as a shipped model (:func:`sand_jax.pretrained.pack`): the
checkpoint chosen on the run's **own validation pairs** (the learning curves' ``train`` entry:
pairs of the training source drawn with the evaluation seed, never trained on), never on the
held-out Middlebury or homography sets, unless ``--step`` names one. The card records the
selection (every checkpoint's validation AUC), the command that regenerates the run, its
training time, the float16 rounding error of the features, and, with ``--scores``, the
held-out tables of ``eval.distances`` / ``eval.matching`` (their JSON files) for the packed
model itself (``pretrained:NAME``): pack, evaluate, then pack again with ``--scores`` and
``--overwrite`` (the weights, and so their digest, are the same).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

import sand_jax
from sand_jax import checkpoint, pretrained
from train.config import TrainConfig, resolve

VALIDATION = "train"  # the learning curves' entry for the training source's evaluation-seed pairs
DOMAIN_PREFIX = "val_"  # the entries of --validation's domains (train.trainer.LearningCurve)


def validation_curve(run: Path) -> dict[int, dict[str, Any]]:
    """``{step: {'global_auc', 'local_auc', 'score', 'domains'}}`` of the run's validation
    pairs (metrics.jsonl). A run with validation domains (``--validation``) is scored by its
    worst domain: ``score`` is the least mean of global and local AUC over ``domains`` (each
    domain's ``{'global_auc', 'local_auc'}``), and the two AUCs are that domain's. A run
    without them is scored on the training source's pairs (``'train'``) alone."""
    curve = {}
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"{path}: no metrics (is {run} a train.main run?)")
    for line in path.read_text().splitlines():
        row = json.loads(line)
        heldout = row.get("heldout", {})
        domains = {k[len(DOMAIN_PREFIX):]: {m: float(v[m]) for m in ("global_auc", "local_auc")}
                   for k, v in heldout.items() if k.startswith(DOMAIN_PREFIX)}
        if not domains and heldout.get(VALIDATION) is not None:
            domains = {VALIDATION: {m: float(heldout[VALIDATION][m]) for m in ("global_auc", "local_auc")}}
        if domains:
            worst = min(domains, key=lambda d: (domains[d]["global_auc"] + domains[d]["local_auc"], d))
            curve[int(row["step"])] = {
                **domains[worst],
                "score": (domains[worst]["global_auc"] + domains[worst]["local_auc"]) / 2,
                "worst": worst,
                "domains": domains,
            }
    return curve


def training_seconds(run: Path) -> float:
    """The run's training time from its log lines (``log_every`` steps at each line's rate)."""
    total, last = 0.0, 0
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        sps = row.get("steps_per_second")
        if sps:
            total += (int(row["step"]) - last) / float(sps)
            last = int(row["step"])
    return total


def select_step(curve: dict[int, dict[str, float]], steps: list[int]) -> int:
    """The saved step with the best validation ``score`` (:func:`validation_curve`: the mean of
    global and local AUC, of the worst validation domain when the run has several), the later
    on ties."""
    scored = [s for s in steps if s in curve]
    if not scored:
        raise SystemExit(f"no saved checkpoint (steps {steps}) has a validation score: pass --step")
    return max(scored, key=lambda s: (curve[s]["score"], s))


def float16_error(variables: dict[str, Any]) -> float:
    """Relative L2 difference of the dense features with the parameters rounded to float16."""
    from skimage import data  # a bundled training photo: this measures rounding, not quality

    image = data.astronaut()[::4, ::4]
    rounded = {"params": _round(variables["params"]), "batch_stats": variables["batch_stats"]}
    a = np.asarray(sand_jax.features(variables, image))
    b = np.asarray(sand_jax.features(rounded, image))
    return float(np.linalg.norm(a - b) / np.linalg.norm(a))


def _round(tree):
    if isinstance(tree, dict):
        return {k: _round(v) for k, v in tree.items()}
    return np.asarray(tree, np.float32).astype(np.float16).astype(np.float32)


def regenerating_command(config: dict[str, Any]) -> str:
    """``python -m train.main`` with every flag where the run's config differs from the default."""
    default = resolve(TrainConfig()).to_json()
    flags = []
    for key, value in sorted(config.items()):
        if key not in default or value == default[key] or key in ("workdir",):
            continue
        text = ",".join(map(str, value)) if isinstance(value, list) else str(value).lower() if isinstance(value, bool) else str(value)
        flags.append(f"--{key.replace('_', '-')} {shlex.quote(text)}")
    return "python -m train.main " + " ".join(flags)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.pretrained", description=__doc__.split("\n\n")[1])
    p.add_argument("run", help="a train.main run directory")
    p.add_argument("--name", required=True, help="the shipped model's name, e.g. 32D-GL")
    p.add_argument("--step", type=int, default=None, help="the checkpoint (default: best validation AUC)")
    p.add_argument("--out", default=str(pretrained.WEIGHTS_DIR), help="folder of the packed files")
    p.add_argument("--scores", nargs="*", default=[], help="eval.distances / eval.matching JSON files")
    p.add_argument("--note", action="append", default=[], help="a line for the card's notes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing packed model")
    args = p.parse_args(argv)
    run = Path(args.run)
    curve = validation_curve(run)
    folder = run / checkpoint.CHECKPOINT_SUBDIR
    steps = sorted(int(d.name) for d in folder.iterdir() if d.is_dir() and d.name.isdigit()) if folder.is_dir() else []
    step = args.step if args.step is not None else select_step(curve, steps)
    variables, config = checkpoint.load(run, step=step)
    scores = {}
    for path in args.scores:
        data = json.loads(Path(path).read_text())
        scores[Path(path).stem] = data
    fields = {
        "command": regenerating_command(config),
        "selection": {
            "rule": (f"best mean of global and local AUC of the worst validation domain "
                     f"({', '.join(sorted(next(iter(curve.values()))['domains']))}: pairs drawn with the "
                     "evaluation seed, never trained on), among saved checkpoints"
                     if curve and VALIDATION not in next(iter(curve.values()))["domains"] else
                     f"best mean of global and local AUC on the run's validation pairs ('{VALIDATION}' "
                     "curve: training-source pairs drawn with the evaluation seed), among saved checkpoints")
                    if args.step is None else f"--step {args.step}",
            "validation_auc": {str(s): curve[s] for s in sorted(curve)},
            "saved_steps": steps,
        },
        "training_seconds": round(training_seconds(run), 1),
        "float16_feature_error": float16_error(variables),
        "heldout": scores,
        "notes": args.note,
    }
    card = pretrained.pack(variables, {**config, "step": step}, args.name, args.out,
                           card_fields=fields, overwrite=args.overwrite)
    shards = ", ".join(f"{file} {digest[:16]}..." for file, digest in sorted(card["sha256"].items()))
    print(f"packed {run}@{step} as {args.name} in {args.out} ({shards}; "
          f"float16 feature error {fields['float16_feature_error']:.2e})")
    for s in sorted(curve):
        mark = " <- shipped" if s == step else ""
        per_domain = "  ".join(f"{d} {v['global_auc']:.2f}/{v['local_auc']:.2f}" for d, v in sorted(curve[s]["domains"].items()))
        print(f"  step {s:5d}: validation score {curve[s]['score']:.2f} ({per_domain}){mark}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
