"""What every evaluation script shares: loading models, held-out data, errors, tables.

Model arguments (``MODEL`` on every command line), optionally prefixed by ``LABEL=`` to name
the row (e.g. ``G=runs/g L=runs/l``):

* a training run directory (its latest checkpoint), its ``checkpoints/`` folder or one step
  folder ``RUN/checkpoints/<step>`` (Orbax, written by ``python -m train.main``);
* a published PyTorch checkpoint file (``.pth``/``.pt``; needs ``torch``);
* ``random:N``: the network with random weights and N descriptor channels (``random:N:SEED``
  for another seed), the "random-init" baseline;
* ``init:RUN``: the step-0 network of the training run ``RUN``, rebuilt from its config and
  seed exactly as ``train.main`` initialised it (:mod:`sand_jax.evaluation.protocol`): the run's *own*
  random initialisation.

Bad input (a path that is neither a run nor a checkpoint, a checkpoint of another format
version, an unreadable image, an unknown photo or source) ends the script with a one-line
``<prog>: error: ...`` on stderr and exit status 2, like an argparse usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sand_jax import evaluation

from sand_jax.evaluation import protocol
from sand_jax import models as models_lib
from sand_jax.atomic import atomic_path, check_folder, write_text_atomic
from sand_jax.cli import guard
from sand_jax.data.formats import read_image
from sand_jax.data.photos import HELDOUT_PHOTOS, TRAIN_PHOTOS
from sand_jax.data.record import PairRecord
from sand_jax.data.sources import build_source, parse_source_spec

# Orbax logs a warning for every read-only checkpoint manager; the scripts only read.
logging.getLogger("absl").setLevel(logging.ERROR)

# The protocol's seed and sizes: the held-out pairs, points and negatives are those of the
# closing evaluation of training, in every report.
EVAL_SEED = protocol.EVAL_SEED
DEFAULT_CROP_HW = protocol.HOMOGRAPHY_EVAL_HW


class EvalError(Exception):
    """A user-facing problem with the command line or its inputs (exit status 2)."""


def cli(prog: str) -> Callable[[Callable[..., int]], Callable[[Sequence[str] | None], int]]:
    """Decorates ``main(argv) -> int`` so that bad input (:class:`EvalError`, the library's
    one-line ``ValueError`` types, an ``OSError`` on a path given) becomes one line on stderr
    (``python -m <prog>: error: ...``) and exit status 2 (:func:`sand_jax.cli.run_main`)."""
    return guard(f"python -m {prog}", errors=(EvalError,))


# --------------------------------------------------------------------------------- models


def dense(model: models_lib.Model, image: np.ndarray) -> np.ndarray:
    """``image (H, W, 3)`` -> float32 ``(H, W, n_dims)``: :meth:`sand_jax.models.Model.dense`,
    refused (:class:`EvalError`) when non-finite: no table shows numbers computed from them."""
    out = model.dense(image)
    if not np.all(np.isfinite(out)):
        raise EvalError(f"{model.label}: the network produced non-finite descriptors")
    return out


def method(model: models_lib.Model) -> evaluation.DenseModel:
    """The model as a row of the evaluation tables (its descriptors checked: :func:`dense`)."""
    return evaluation.DenseModel(lambda image: dense(model, image), name=model.label)


# The MODEL strings are resolved by the library (sand_jax.models), shared with
# ``python -m sand_jax export`` and ``describe``; the cache is shared with it too.
def load_model(arg: str) -> models_lib.Model:
    """Loads one model argument (see the module docstring), labelled by its LABEL if it has one."""
    try:
        label, spec = models_lib.split_label(arg)  # an empty LABEL is refused, not defaulted
    except models_lib.ModelSpecError as e:
        raise EvalError(str(e)) from None
    if not spec.strip() or spec.strip() in ("init:", "random:"):
        # An empty path would silently mean the current directory.
        raise EvalError(f"{arg!r}: empty MODEL (expected [LABEL=]RUN, a checkpoint, a .pth file, random:N, init:RUN or pretrained:NAME)")
    try:
        model = models_lib.load_model_spec(spec)
    except models_lib.ModelSpecError as e:
        raise EvalError(str(e)) from None
    return model.with_label(label) if label else model


def check_model_args(args: Sequence[str]) -> None:
    """Refuses (:class:`EvalError`, one line naming it) every ``[LABEL=]MODEL`` argument whose
    string alone is wrong (an empty LABEL or MODEL, ``random:32:-1``, a seed beyond 2**32,
    ``pretrained:../x``: :func:`sand_jax.models.check_spec`), reading no file and compiling
    nothing, so that the programs can call it before their slow steps (opening data sets)."""
    for arg in args:
        try:
            label, spec = models_lib.split_label(arg)
        except models_lib.ModelSpecError as e:
            raise EvalError(str(e)) from None
        try:
            models_lib.check_spec(spec)
        except models_lib.ModelSpecError as e:  # named as typed: 'G=' is "'G=': empty MODEL"
            raise EvalError(str(e) if spec == arg else f"{arg!r}: {e}") from None


def load_models(args: Sequence[str]) -> list[models_lib.Model]:
    """Loads every model argument (each checked first: :func:`check_model_args`); labels are
    made unique by a ``#k`` suffix."""
    check_model_args(args)
    models = [load_model(a) for a in args]
    seen: dict[str, int] = {}
    for i, m in enumerate(models):
        if m.label in seen:
            seen[m.label] += 1
            models[i] = m.with_label(f"{m.label}#{seen[m.label]}")
        else:
            seen[m.label] = 1
    return models


def safe_name(label: str) -> str:
    """``label`` as a file-name part: runs of characters other than ``A-Za-z0-9_.-`` become ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


def check_labels(labels: Sequence[str], *, reserved: Sequence[str] = (), files: str = "{label}") -> None:
    """Refuses (:class:`EvalError`, one line) labels that are not unique, that equal a
    ``reserved`` one (a baseline's row), or that would name one output file (``files`` with
    ``{label}`` replaced by :func:`safe_name`; compared without case, for case-insensitive
    file systems). Rows and files of two methods are then never merged or overwritten."""
    seen: dict[str, str] = {}
    for label in [*labels, *reserved]:
        if not label or label.startswith("."):
            raise EvalError(f"label {label!r}: must be a non-empty name not starting with '.'")
        key = safe_name(label).lower()
        if key in seen:
            other = seen[key]
            what = (f"two methods are labelled {label!r}" if other == label else
                    f"labels {other!r} and {label!r} name one file {files.format(label=safe_name(label))}")
            hint = ("rename the model (LABEL=MODEL) or switch the baselines off (--no-baselines)" if {label, other} & set(reserved)
                    else "give each MODEL its own LABEL=")
            raise EvalError(f"{what}: labels must be unique; {hint}")
        seen[key] = label


def random_init_models(models: Sequence[models_lib.Model]) -> list[models_lib.Model]:
    """One random-weight network per distinct descriptor size among ``models``."""
    dims = sorted({m.n_dims for m in models})
    return [load_model(f"random:{n}") for n in dims]


# ----------------------------------------------------------------------------------- data


def add_model_arguments(parser: argparse.ArgumentParser, *, random_init: bool = True,
                        baselines: str | None = "ORB, SIFT and raw-patch rows") -> None:
    """The positional MODEL arguments, ``--random-init`` (where ``random_init``) and
    ``--baselines`` (where ``baselines`` names what it adds)."""
    parser.add_argument("models", nargs="+", metavar="MODEL",
                        help="[LABEL=]" + models_lib.MODEL_HELP)
    if random_init:
        parser.add_argument("--random-init", action=argparse.BooleanOptionalAction, default=True,
                            help="add the network with random weights (default on)")
    if baselines is not None:
        parser.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                            help=f"add {baselines} (default on)")


def add_descriptor_baseline_arguments(parser: argparse.ArgumentParser) -> None:
    """The SIFT and raw-patch baselines' sizes, alike in every program that scores them."""
    parser.add_argument("--sift-size", type=float, default=5.0, help="SIFT keypoint diameter (px)")
    parser.add_argument("--patch-size", type=int, default=7, help="raw patch side (odd, px)")


def report_written(paths: Sequence[str]) -> None:
    """Print one ``wrote PATH`` line per file a program wrote."""
    for path in paths:
        print(f"wrote {path}")


def add_data_arguments(parser: argparse.ArgumentParser, *, homography_only: bool = False) -> None:
    """The held-out data options shared by the scripts."""
    g = parser.add_argument_group("held-out data")
    if not homography_only:
        g.add_argument("--middlebury-scale", type=float, default=0.5,
                       help="resize factor of the Middlebury motorcycle pair (default 0.5: 250x370)")
        g.add_argument("--no-middlebury", action="store_true", help="skip the Middlebury pairs")
        g.add_argument("--middlebury-all-gt", action="store_true",
                       help="also the Middlebury pair wherever the ground truth has a disparity "
                            "(occluded pixels included, 20 px margins, half size: set 'middlebury-all-gt')")
    g.add_argument("--photos", nargs="+", default=None, metavar="PHOTO",
                   help="held-out photos for homography pairs: skimage names or image files "
                        f"(default: {' '.join(sand_jax_heldout())})")
    g.add_argument("--pairs-per-photo", type=int, default=1, help="homography pairs per photo (default 1)")
    g.add_argument("--crop", type=int, nargs=2, default=DEFAULT_CROP_HW, metavar=("H", "W"),
                   help="homography pair size (default %(default)s)")
    g.add_argument("--no-homography", action="store_true", help="skip the homography pairs")
    if not homography_only:
        g.add_argument("--source", action="append", default=None, metavar="SPEC",
                       help="also evaluate on a data source of sand_jax.data.sources, as "
                            "NAME:key=value,... (e.g. kitti:root=/data/kitti,sequences=08); "
                            "repeatable. crop_hw and n_positives default to --crop and --points")
        g.add_argument("--source-pairs", type=int, default=4, help="records drawn per --source")
    g.add_argument("--points", type=int, default=2000, help="ground-truth points per pair (default 2000)")
    g.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of pairs, points and negatives")


def sand_jax_heldout() -> tuple[str, ...]:
    return HELDOUT_PHOTOS


def _photo(arg: str):
    """A held-out photo name, or an image file read as float RGB."""
    if arg in TRAIN_PHOTOS:
        raise EvalError(f"{arg!r} is a training photo; evaluate on held-out photos only "
                        f"({', '.join(HELDOUT_PHOTOS)}) or on your own image files")
    if arg in HELDOUT_PHOTOS:
        return arg
    if not os.path.exists(arg):
        raise EvalError(f"{arg}: neither a held-out photo ({', '.join(HELDOUT_PHOTOS)}) nor an image file")
    return read_image(arg)


def positive_int(name: str, value: int) -> int:
    if value < 1:
        raise EvalError(f"{name} must be at least 1, got {value}")
    return value


def heldout_records(args: argparse.Namespace) -> dict[str, list[PairRecord]]:
    """Named lists of held-out records, as the data options select."""
    positive_int("--points", args.points)
    sets: dict[str, list[PairRecord]] = {}
    if not getattr(args, "no_middlebury", True):
        if not 0 < args.middlebury_scale <= 1:
            raise EvalError(f"--middlebury-scale must be in (0, 1], got {args.middlebury_scale}")
        sets["middlebury"] = protocol.middlebury_set(args.points, scale=args.middlebury_scale, seed=args.seed)
    if getattr(args, "middlebury_all_gt", False):
        sets["middlebury-all-gt"] = protocol.middlebury_all_gt_set(args.points, seed=args.seed)
    if not args.no_homography:
        positive_int("--pairs-per-photo", args.pairs_per_photo)
        if min(args.crop) < 16:
            raise EvalError(f"--crop must be at least 16 x 16, got {args.crop}")
        photos = [_photo(p) for p in (args.photos or sand_jax_heldout())]
        sets["homography"] = protocol.homography_set(
            args.points, photos=photos, crop_hw=tuple(args.crop),
            pairs_per_photo=args.pairs_per_photo, seed=args.seed,
        )
    for spec in getattr(args, "source", None) or ():
        try:
            name, options = parse_source_spec(spec)
            options.setdefault("n_positives", str(args.points))
            options.setdefault("crop_hw", f"{args.crop[0]}x{args.crop[1]}")
            source = build_source(name, **options)
            count = positive_int("--source-pairs", args.source_pairs)
            sets[spec] = protocol.source_set(source, count, seed=args.seed)
        except ValueError as e:  # DataError included
            raise EvalError(f"--source {spec}: {e}") from None
    if not sets:
        raise EvalError("no held-out data selected (all sets were switched off)")
    return sets


def eval_key(seed: int) -> jax.Array:
    return jax.random.key(seed)


# --------------------------------------------------------------------------------- output


def fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "NA"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4g}" if abs(value) >= 1e4 else f"{value:.{digits}f}"
    return str(value)


def text_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A plain aligned table for the terminal."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows])


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else str(x)  # JSON has no inf / nan
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def check_out(out_dir: str | None) -> None:
    """Refuses an ``--out`` that cannot become a folder (a file, under a file, not writable)
    before any evaluation runs."""
    if not out_dir:
        return
    check_folder(out_dir, EvalError, file="--out {path}: exists and is not a folder",
                 under_file="--out {path}: cannot be created: {where} is a file",
                 read_only="--out {path}: cannot be created or written: {where} is not writable")


def write_atomically(path: str | os.PathLike, write: Callable[[str], Any]) -> None:
    """``write(tmp)`` into a fresh temporary file beside ``path``, then renamed onto ``path``:
    never a half-written file under the final name (a reader sees the old file or the new), and
    no fixed temporary name that could be a user's file. The file gets the mode a plain
    ``open(path, 'w')`` would give it."""
    with atomic_path(path) as tmp:
        write(tmp)


def write_text_atomically(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` into ``path`` atomically (:func:`write_atomically`)."""
    write_text_atomic(path, text)


def write_outputs(out_dir: str | None, stem: str, results: dict[str, Any], markdown: str) -> list[str]:
    """Writes ``<stem>.json`` and ``<stem>.md`` into ``out_dir`` (created), each atomically
    (:func:`write_text_atomically`); returns the paths."""
    if not out_dir:
        return []
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomically(out / f"{stem}.json", json.dumps(_jsonable(results), indent=2) + "\n")
        write_text_atomically(out / f"{stem}.md", markdown + "\n")
    except OSError as e:
        raise EvalError(f"cannot write to --out {out_dir}: {e}") from None
    return [str(out / f"{stem}.json"), str(out / f"{stem}.md")]


def model_info(models: Sequence[models_lib.Model]) -> list[dict[str, Any]]:
    return [
        {"label": m.label, "spec": m.spec, "n_dims": m.n_dims, "mining": m.mining,
         "step": m.config.get("step"), "preset": m.config.get("preset")}
        for m in models
    ]
