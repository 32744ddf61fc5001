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

Bad input is one ``python -m train.pretrained: error: ...`` line and exit status 2, before
anything is loaded or written: a name that is not plain, an ``--out`` that cannot take the
files, a packed model of that name without ``--overwrite``, a run that is not a ``train.main``
SAND run (a ``train.disparity`` or ``train.posenet`` run is refused by its kind), unreadable
metrics or ``--scores`` files.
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
from sand_jax.cli import run_main
from train.config import TrainConfig, resolve
from train.rundir import CONFIG_FILE

VALIDATION = "train"  # the learning curves' entry for the training source's evaluation-seed pairs
DOMAIN_PREFIX = "val_"  # the entries of --validation's domains (train.trainer.LearningCurve)
PROG = "python -m train.pretrained"


class PackError(ValueError):
    """A run, option or file the packer cannot use (one line naming it; exit status 2)."""


def validation_curve(run: Path) -> dict[int, dict[str, Any]]:
    """``{step: {'global_auc', 'local_auc', 'score', 'domains'}}`` of the run's validation
    pairs (metrics.jsonl). A run with validation domains (``--validation``) is scored by its
    worst domain: ``score`` is the least mean of global and local AUC over ``domains`` (each
    domain's ``{'global_auc', 'local_auc'}``), and the two AUCs are that domain's. A run
    without them is scored on the training source's pairs (``'train'``) alone."""
    curve = {}
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise PackError(f"{path}: no metrics (is {run} a train.main run?)")
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            row = json.loads(line)
            heldout = row.get("heldout", {})
            domains = {k[len(DOMAIN_PREFIX):]: {m: float(v[m]) for m in ("global_auc", "local_auc")}
                       for k, v in heldout.items() if k.startswith(DOMAIN_PREFIX)}
            if not domains and heldout.get(VALIDATION) is not None:
                domains = {VALIDATION: {m: float(heldout[VALIDATION][m]) for m in ("global_auc", "local_auc")}}
            if domains:
                int(row["step"])
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise PackError(f"{path}: line {number} is not a metrics row of train.main "
                            f"({type(e).__name__}: {e})") from None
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
        raise PackError(f"no saved checkpoint (steps {steps}) has a validation score: pass --step")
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


def check_run(run: Path) -> None:
    """Refuses a RUN that is not a ``train.main`` SAND run by the kind its ``config.json``
    names (a ``train.disparity`` or ``train.posenet`` run would otherwise be packed as a SAND
    model whose card command ``train.main`` refuses); the checkpoint's own kind is checked again
    when it is loaded."""
    if not run.is_dir():
        raise PackError(f"{run}: no such run directory")
    config_path = run / CONFIG_FILE
    if config_path.is_file():
        try:
            stored = json.loads(config_path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise PackError(f"{config_path}: unreadable ({type(e).__name__}: {e})") from None
        if not isinstance(stored, dict):
            raise PackError(f"{config_path}: not a run's config (a JSON {type(stored).__name__})")
        checkpoint.check_kind(stored, "sand", str(run))


def read_scores(paths: list[str]) -> dict[str, Any]:
    """``{stem: table}`` of the ``--scores`` JSON files (one line naming a file that cannot be
    read or parsed)."""
    scores = {}
    for path in paths:
        try:
            scores[Path(path).stem] = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise PackError(f"--scores {path}: unreadable ({getattr(e, 'strerror', None) or e})") from None
    return scores


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[1])
    p.add_argument("run", help="a train.main run directory")
    p.add_argument("--name", required=True, help="the shipped model's name, e.g. 32D-GL (a plain name)")
    p.add_argument("--step", type=int, default=None, help="the checkpoint (default: best validation AUC)")
    p.add_argument("--out", default=str(pretrained.WEIGHTS_DIR), help="folder of the packed files")
    p.add_argument("--scores", nargs="*", default=[], help="eval.distances / eval.matching JSON files")
    p.add_argument("--note", action="append", default=[], help="a line for the card's notes")
    p.add_argument("--version", type=int, default=1,
                   help="the model's release number on its card (1 for a new NAME; one more than the "
                        "card it replaces, whose figures go to docs/changelog.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing packed model")
    args = p.parse_args(argv)
    # Bad input is one line and exit 2 (sand_jax.cli), never a traceback.
    return run_main(PROG, lambda: _pack(args))


def _pack(args: argparse.Namespace) -> int:
    # Everything that can be refused is checked before the checkpoint is loaded.
    if args.version < 1:
        raise PackError(f"--version must be >= 1, got {args.version}")
    pretrained.check_destination(args.name, args.out, overwrite=args.overwrite)
    run = Path(args.run)
    check_run(run)
    scores = read_scores(args.scores)
    curve = validation_curve(run)
    folder = run / checkpoint.CHECKPOINT_SUBDIR
    steps = sorted(int(d.name) for d in folder.iterdir() if d.is_dir() and d.name.isdigit()) if folder.is_dir() else []
    step = args.step if args.step is not None else select_step(curve, steps)
    variables, config = checkpoint.load(run, step=step, kind="sand")
    fields = {
        "version": args.version,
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
