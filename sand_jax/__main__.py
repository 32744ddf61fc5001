"""``python -m sand_jax export|describe``: SAND features outside sand-jax's Python.

    python -m sand_jax export MODEL --onnx OUT.onnx [--stablehlo OUT.jaxexport] --hw H,W
                                    [--batch N | --dims B|none] [--force]
    python -m sand_jax describe MODEL INPUT... --out DIR [--half] [--stride K]
                                    [--keypoints N [--detector orb|gftt]] [--tile TH,TW]
                                    [--batch-size N] [--force]

MODEL is what the evaluation scripts accept (:mod:`sand_jax.models`): a run directory, a
checkpoint folder, a published ``.pt``/``.pth`` file, ``random:N[:SEED]`` or ``init:RUN``.

Exit status: 0 on success; 2 with one ``python -m sand_jax <command>: error: ...`` line on
stderr for bad arguments or a MODEL that cannot be loaded (nothing is written then); 1 when
``describe`` had to skip images it could not describe (unreadable, a float image with NaN
pixels or values outside [0, 1], non-finite features: each is named on stderr, all others are
written). A failure during ``describe`` that is not one image's (the network's features are
non-finite for the whole first batch, an output that cannot be written) is exit status 2
with one line.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from sand_jax import describe, export, models
from sand_jax.checkpoint import CheckpointError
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
    return ap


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


def _export(args: argparse.Namespace) -> int:
    if not args.onnx and not args.stablehlo:
        return _fail("export", "nothing to write: pass --onnx OUT.onnx and/or --stablehlo OUT")
    padding = DEFAULT_PADDING if args.padding is None else args.padding
    if not 0 <= padding <= MAX_PADDING:
        return _fail("export", f"--padding must be 0..{MAX_PADDING}, got {padding}")
    targets = [p for p in (args.onnx, args.stablehlo) if p]
    try:
        batch = _export_batch(args.dims, args.batch)
        hw = export.check_hw(args.hw)
        # Every destination is checked before the (slow) conversions, not between them; one
        # file under two spellings (out/s.bin, out/./s.bin, a symlink) is refused even with --force.
        export.check_output_paths(targets, args.force)
        variables, info = models.load_model_spec(args.model)
        written = []
        if args.onnx:
            written.append(export.export_onnx(variables, args.onnx, hw=hw, batch=batch,
                                              padding=padding, overwrite=args.force))
        if args.stablehlo:
            written.append(export.export_stablehlo(variables, args.stablehlo, hw=hw, batch=batch,
                                                   padding=padding, overwrite=args.force))
    except (export.ExportError, models.ModelSpecError, CheckpointError) as e:
        return _fail("export", str(e))
    except OSError as e:  # e.g. the disk filled up while writing (never a half-written file)
        return _fail("export", f"{e.filename or 'output'}: cannot be written ({e.strerror or e})")
    batch = "B" if batch is None else str(batch)
    shape = f"images ({batch}, {hw[0]}, {hw[1]}, 3) -> features ({batch}, {hw[0]}, {hw[1]}, {info.n_dims})"
    for path in written:
        print(f"wrote {path}: {shape}")
    return 0


def _describe(args: argparse.Namespace) -> int:
    padding = DEFAULT_PADDING if args.padding is None else args.padding
    try:
        if not 0 <= padding <= MAX_PADDING:
            raise describe.DescribeError(f"--padding must be 0..{MAX_PADDING}, got {padding}")
        options = describe.Options(
            half=args.half, stride=args.stride, keypoints=args.keypoints, detector=args.detector,
            tile=args.tile, batch_size=args.batch_size, padding=padding,
        )
        options.check()
        items = describe.collect_inputs(args.inputs)
        outputs = describe.plan_outputs(items, args.out, overwrite=args.force)
        variables, info = models.load_model_spec(args.model)
    except (describe.DescribeError, models.ModelSpecError, CheckpointError) as e:
        return _fail("describe", str(e))
    progress = None if args.quiet else describe.ProgressBar(len(items), stream=sys.stderr)

    def on_error(path: str, reason: str) -> None:
        if progress is not None:
            progress.clear()
        print(f"{PROG} describe: skipped {path}: {' '.join(reason.split())}", file=sys.stderr)

    try:
        summary = describe.describe_files(
            variables, items, outputs, options,
            group_sizes=info.group_sizes, l2_normalize=bool(info.config.get("l2_normalize")),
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


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one subcommand; returns the exit status (module docstring)."""
    logging.getLogger("absl").setLevel(logging.ERROR)  # Orbax's read-only manager warnings
    args = _parser().parse_args(argv)
    if args.command == "export":
        return _export(args)
    return _describe(args)


if __name__ == "__main__":
    sys.exit(main())
