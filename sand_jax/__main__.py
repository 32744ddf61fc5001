"""``python -m sand_jax export|describe|match``: SAND features outside sand-jax's Python.

    python -m sand_jax export MODEL --onnx OUT.onnx [--stablehlo OUT.jaxexport] --hw H,W
                                    [--batch N | --dims B|none] [--force]
    python -m sand_jax describe MODEL INPUT... --out DIR [--half] [--stride K]
                                    [--keypoints N [--detector orb|gftt]] [--tile TH,TW]
                                    [--batch-size N] [--force]
    python -m sand_jax match MODEL IMAGE1 IMAGE2 --out DIR [--detector sand|sift|orb|gftt|dense]
                                    [--keypoints N] [--matcher mnn|snn|smnn] [--ratio R]
                                    [--model homography|fundamental|none] [--threshold PX]
                                    [--resolution F] [--compare sift,orb] [--tile TH,TW] [--force]

MODEL is what the evaluation scripts accept (:mod:`sand_jax.models`): a run directory, a
checkpoint folder, a published ``.pt``/``.pth`` file, ``random:N[:SEED]``, ``init:RUN`` or
``pretrained:NAME``.

Exit status: 0 on success; 2 with one ``python -m sand_jax <command>: error: ...`` line on
stderr for bad arguments or a MODEL that cannot be loaded (nothing is written then); 1 when
``describe`` had to skip images it could not describe (unreadable, a float image with NaN
pixels or values outside [0, 1], non-finite features: each is named on stderr, all others are
written). A failure during ``describe`` that is not one image's (the network's features are
non-finite for the whole first batch, an output that cannot be written) is exit status 2
with one line. ``match`` (:mod:`sand_jax.match`) exits 2 with one line, before writing
anything, for an image that cannot be read, a grey image against a colour one, a non-empty
``--out`` without ``--force``, maps too large for the memory available (naming the ``--tile``
that fits) and fewer SAND matches than ``--model`` needs.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence

from sand_jax import describe, export, match, models
from sand_jax.checkpoint import CheckpointError
from sand_jax.cli import run_main
from sand_jax.describe import MAX_BATCH_PIXELS, MAX_BATCH_SIZE, MAX_KEYPOINTS
from sand_jax.models import MODEL_HELP
from sand_jax.nn.network import DEFAULT_PADDING
from sand_jax.tiling import MIN_TILE

PROG = "python -m sand_jax"
MAX_PADDING = 512  # px of zero border: the published network's is 50; each side pads the whole image


class _Parser(argparse.ArgumentParser):
    """argparse's usage errors as one ``error:`` line (no usage block), exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        sys.exit(2)


def _pair(text: str) -> tuple[int, int]:
    """``'H,W'`` (or ``HxW``) -> two positive ints."""
    parts = text.replace("x", ",").split(",")
    try:
        a, b = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two integers H,W, got {text!r}") from None
    if a < 1 or b < 1:
        raise argparse.ArgumentTypeError(f"expected two positive integers H,W, got {text!r}")
    return a, b


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    ex = sub.add_parser("export", help="write the network as ONNX and/or StableHLO",
                        description="Writes the network (weights included) as ONNX (jax2onnx) "
                        "and/or serialised StableHLO (jax.export): input 'images' float32 "
                        "(B, H, W, 3) in [0, 1], output 'features' float32 (B, H, W, n_dims).")
    ex.add_argument("model", metavar="MODEL", help=MODEL_HELP)
    ex.add_argument("--onnx", metavar="OUT.onnx", help="write an ONNX model here")
    ex.add_argument("--stablehlo", metavar="OUT", help="write serialised jax.export StableHLO here "
                    "(reload with jax.export.deserialize)")
    ex.add_argument("--hw", type=_pair, metavar="H,W",
                    help="the input's spatial size, fixed in the artefact (required: dynamic H, W "
                    "cannot be traced through the network's align-corners resizes and pyramid)")
    ex.add_argument("--batch", type=_positive, default=None, metavar="N",
                    help="a fixed batch size (default: a symbolic batch, any B)")
    ex.add_argument("--dims", default=None, metavar="B|none",
                    help="the input dimensions left symbolic: 'B' (the default without --batch) "
                    "or 'none' (batch fixed at --batch, default 1); H and W cannot be (refused "
                    "with the reason)")
    ex.add_argument("--padding", type=int, default=None,
                    help=f"the network's zero border, 0..{MAX_PADDING} px (default 50, the published network's)")
    ex.add_argument("--force", action="store_true", help="overwrite existing output files")

    de = sub.add_parser("describe", help="dense features or keypoint descriptors of images, one .npz each",
                        description="One OUT/<relative name>.npz per image: 'features' (H, W, D) "
                        "dense descriptors, or with --keypoints 'keypoints' (N, 2) x, y, "
                        "'descriptors' (N, D) and 'scores' (N,).")
    de.add_argument("model", metavar="MODEL", help=MODEL_HELP)
    de.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders (searched "
                    "recursively) or quoted glob patterns")
    de.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    de.add_argument("--half", action="store_true", help="store float16 instead of float32")
    de.add_argument("--stride", type=_positive, default=1, metavar="K",
                    help="keep every K-th row and column of the dense map (default 1)")
    de.add_argument("--keypoints", type=_positive, default=None, metavar="N",
                    help="store N keypoints and their descriptors instead of the dense map "
                    f"(N at most {MAX_KEYPOINTS})")
    de.add_argument("--detector", choices=("orb", "gftt"), default="orb",
                    help="keypoint detector of sand_jax.matching (default orb)")
    de.add_argument("--tile", type=_pair, default=None, metavar="TH,TW",
                    help="compute each map tile by tile (bounded memory; same result); each side "
                    f"at least {MIN_TILE} px (smaller tiles recompute the encoder's overlap many "
                    "times over)")
    de.add_argument("--batch-size", type=_positive, default=4, metavar="N",
                    help=f"images of one size per network call (default 4, at most {MAX_BATCH_SIZE}; "
                    f"fewer where N images would exceed {MAX_BATCH_PIXELS / 2**20:g} Mpx together)")
    de.add_argument("--padding", type=int, default=None,
                    help=f"the network's zero border, 0..{MAX_PADDING} px (default 50, the published network's)")
    de.add_argument("--force", action="store_true", help="overwrite existing .npz files")
    de.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_match_parser(sub)
    return ap


def _add_match_parser(sub) -> None:
    d = match.MatchOptions()
    ma = sub.add_parser("match", help="match two images: keypoints, SAND descriptors, a matcher, a robust model",
                        description="Keypoints of both images, SAND descriptors sampled there, a matcher "
                        "and a robust model (sand_jax.match). Writes DIR/matches.jpg (the images side by "
                        "side, inlier lines green, outliers red) and DIR/matches.npz (points1, points2, "
                        "scores, inliers, matrix, ...); with --compare the same per descriptor "
                        "(matches_<name>.*) and DIR/compare.jpg. Prints one line per descriptor.")
    ma.add_argument("model", metavar="MODEL", help=MODEL_HELP)
    ma.add_argument("image1", metavar="IMAGE1", help="the first image file")
    ma.add_argument("image2", metavar="IMAGE2", help="the second image file")
    ma.add_argument("--out", required=True, metavar="DIR", help="output folder (created; an existing "
                    "non-empty one needs --force)")
    ma.add_argument("--detector", choices=match.DETECTORS, default=d.detector,
                    help=f"keypoints: SAND's own (sand_jax.keypoints), SIFT's, ORB's, Shi-Tomasi corners "
                    f"(gftt) or every --stride-th pixel (dense); default {d.detector}")
    ma.add_argument("--keypoints", type=_positive, default=d.keypoints, metavar="N",
                    help=f"keypoints per image (default {d.keypoints}; not used by dense)")
    ma.add_argument("--stride", type=_positive, default=d.stride, metavar="K",
                    help=f"dense: every K-th pixel of each row and column (default {d.stride})")
    ma.add_argument("--matcher", choices=match.MATCHERS, default=d.matcher,
                    help="mutual nearest neighbours, Lowe's ratio test, or both (kornia's semantics; "
                    f"default {d.matcher})")
    ma.add_argument("--ratio", type=float, default=None, metavar="R",
                    help="the ratio test's threshold of snn / smnn (default 0.8 / 0.95)")
    ma.add_argument("--model", dest="fit", choices=match.MODELS, default=d.model,
                    help=f"the robust model fitted to the matches (default {d.model})")
    ma.add_argument("--estimator", choices=match.ESTIMATORS, default=d.estimator,
                    help=f"cv2.USAC_MAGSAC or cv2.RANSAC (default {d.estimator})")
    ma.add_argument("--threshold", type=float, default=d.threshold, metavar="PX",
                    help=f"the model's inlier threshold in pixels (default {d.threshold:g})")
    ma.add_argument("--resolution", type=float, default=d.resolution, metavar="F",
                    help="compute the dense maps on the images resized by F in (0, 1] (faster; "
                    "keypoints stay in full-resolution pixels; default 1)")
    ma.add_argument("--compare", default="", metavar="sift,orb",
                    help="also match these descriptors at the same keypoints, and write compare.jpg")
    ma.add_argument("--tile", type=_pair, default=None, metavar="TH,TW",
                    help=f"compute each map tile by tile (bounded memory; each side at least {MIN_TILE} px)")
    ma.add_argument("--padding", type=int, default=None,
                    help=f"the network's zero border, 0..{MAX_PADDING} px (default 50, the published network's)")
    ma.add_argument("--force", action="store_true", help="write into an existing non-empty --out")


def _fail(command: str, message: str) -> int:
    print(f"{PROG} {command}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def _export_batch(dims: str | None, batch: int | None) -> int | None:
    """The export's batch (``None``: symbolic) from ``--dims`` and ``--batch``."""
    if dims is None:
        return batch
    names = {d.strip().upper() for d in dims.split(",") if d.strip()}
    unknown = names - {"B", "H", "W", "NONE"}
    if unknown or not names or ("NONE" in names and len(names) > 1):
        raise export.ExportError(f"--dims must be B, none, or a list of B, H, W; got {dims!r}")
    if names & {"H", "W"}:
        export.check_hw(None)  # raises with the reason
    if "B" in names:
        if batch is not None:
            raise export.ExportError(f"--dims B (a symbolic batch) contradicts --batch {batch}")
        return None
    return 1 if batch is None else batch


def _padding(args: argparse.Namespace, error: type[Exception]) -> int:
    """``--padding`` (the default where not given), refused as ``error`` outside 0..MAX_PADDING."""
    padding = DEFAULT_PADDING if args.padding is None else args.padding
    if not 0 <= padding <= MAX_PADDING:
        raise error(f"--padding must be 0..{MAX_PADDING}, got {padding}")
    return padding


def _export(args: argparse.Namespace) -> int:
    if not args.onnx and not args.stablehlo:
        return _fail("export", "nothing to write: pass --onnx OUT.onnx and/or --stablehlo OUT")
    try:
        padding = _padding(args, ValueError)
    except ValueError as e:
        return _fail("export", str(e))
    targets = [p for p in (args.onnx, args.stablehlo) if p]
    try:
        batch = _export_batch(args.dims, args.batch)
        hw = export.check_hw(args.hw)
        # Every destination is checked before the (slow) conversions, not between them; one
        # file under two spellings (out/s.bin, out/./s.bin, a symlink) is refused even with --force.
        export.check_output_paths(targets, args.force)
        model = models.load_model_spec(args.model)
        written = []
        if args.onnx:
            written.append(export.export_onnx(model.variables, args.onnx, hw=hw, batch=batch,
                                              padding=padding, overwrite=args.force))
        if args.stablehlo:
            written.append(export.export_stablehlo(model.variables, args.stablehlo, hw=hw, batch=batch,
                                                   padding=padding, overwrite=args.force))
    except (export.ExportError, models.ModelSpecError, CheckpointError) as e:
        return _fail("export", str(e))
    except OSError as e:  # e.g. the disk filled up while writing (never a half-written file)
        return _fail("export", f"{e.filename or 'output'}: cannot be written ({e.strerror or e})")
    batch = "B" if batch is None else str(batch)
    shape = f"images ({batch}, {hw[0]}, {hw[1]}, 3) -> features ({batch}, {hw[0]}, {hw[1]}, {model.n_dims})"
    for path in written:
        print(f"wrote {path}: {shape}")
    return 0


def _describe(args: argparse.Namespace) -> int:
    try:
        padding = _padding(args, describe.DescribeError)
        options = describe.Options(
            half=args.half, stride=args.stride, keypoints=args.keypoints, detector=args.detector,
            tile=args.tile, batch_size=args.batch_size, padding=padding,
        )
        options.check()
        items = describe.collect_inputs(args.inputs)
        outputs = describe.plan_outputs(items, args.out, overwrite=args.force)
        model = models.load_model_spec(args.model)
    except (describe.DescribeError, models.ModelSpecError, CheckpointError) as e:
        return _fail("describe", str(e))
    progress = None if args.quiet else describe.ProgressBar(len(items), stream=sys.stderr)

    def on_error(path: str, reason: str) -> None:
        if progress is not None:
            progress.clear()
        print(f"{PROG} describe: skipped {path}: {' '.join(reason.split())}", file=sys.stderr)

    try:
        summary = describe.describe_files(
            model, items, outputs, options,
            on_done=None if progress is None else progress.advance, on_error=on_error,
        )
    except describe.DescribeError as e:
        if progress is not None:
            progress.clear()
        return _fail("describe", str(e))
    if progress is not None:
        progress.close()
    print(summary.line(args.out))
    return 1 if summary.failed else 0


def _match(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    try:
        padding = _padding(args, match.MatchError)
        options = match.MatchOptions(
            detector=args.detector, keypoints=args.keypoints, stride=args.stride, matcher=args.matcher,
            ratio=args.ratio, model=args.fit, estimator=args.estimator, threshold=args.threshold,
            resolution=args.resolution, tile=args.tile, padding=padding,
            compare=tuple(c.strip().lower() for c in args.compare.split(",") if c.strip()),
        )
        options.check()
        match.check_output_dir(args.out, force=args.force)
        image1, image2 = match.read_pair(args.image1, args.image2)
        model = models.load_model_spec(args.model)
        result = match.match_pair(model, image1, image2, options, memory_limit=match.available_memory())
    except (match.MatchError, models.ModelSpecError, CheckpointError) as e:
        return _fail("match", str(e))
    try:
        written = match.write_outputs(args.out, result, image1, image2)
    except OSError as e:  # e.g. a full disk (each file is whole or absent: sand_jax.atomic)
        return _fail("match", f"{e.filename or args.out}: cannot be written ({e.strerror or e})")
    lines = result.summary()
    lines[0] += f"; {len(written)} files -> {args.out} in {time.perf_counter() - start:.1f} s"
    print("\n".join(lines))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one subcommand; returns the exit status (module docstring)."""
    logging.getLogger("absl").setLevel(logging.ERROR)  # Orbax's read-only manager warnings
    args = _parser().parse_args(argv)
    # Bad input the subcommand does not catch itself (a ValueError or OSError from underneath)
    # is one line and exit 2 too, never a traceback (sand_jax.cli).
    return run_main(f"{PROG} {args.command}", lambda: _dispatch(args))


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "export":
        return _export(args)
    if args.command == "match":
        return _match(args)
    return _describe(args)


if __name__ == "__main__":
    sys.exit(main())
