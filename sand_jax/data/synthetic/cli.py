"""The command line of the long synthetic KITTI drive (:func:`write_synthetic_kitti_route`)::

    python -m sand_jax.data.synthetic --out DIR [--frames 300] [--speed 1.0] [--size 128x416]
        [--seed 0] [--sequence 00] [--cameras 0,1,2,3] [--no-lidar] [--no-occluders]
        [--supersample 2]

Bad input is one line on stderr and exit status 2, with nothing written.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from typing import NoReturn

import numpy as np

from sand_jax.data.synthetic.routes import route_length
from sand_jax.data.synthetic.writers import MAX_IMAGE_SIDE, MAX_SUPERSAMPLE, write_synthetic_kitti_route

__all__ = ["build_parser", "main"]


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse prints the usage too: one line only
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"--size must be HxW like 128x416, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog="python -m sand_jax.data.synthetic",
        description="Writes a long synthetic KITTI odometry sequence (a drive through textured "
                    "streets with turns, exact poses) for eval.odometry and the KITTI readers.",
    )
    p.add_argument("--out", required=True, help="KITTI odometry root to write (sequences/, poses/); an "
                   "existing sequence or poses file is never overwritten (refused)")
    p.add_argument("--frames", type=int, default=300, help="frames (default 300)")
    p.add_argument("--speed", type=float, default=1.0, help="metres per frame (default 1.0, KITTI's ~10 Hz)")
    p.add_argument("--size", type=_size, default=(128, 416),
                   help=f"image HxW, 8..{MAX_IMAGE_SIDE} px a side (default 128x416)")
    p.add_argument("--seed", type=int, default=0, help="route and scene seed (default 0)")
    p.add_argument("--sequence", default="00", help="sequence name (default 00)")
    p.add_argument("--cameras", default="0,1,2,3",
                   help="image folders to write, e.g. 2,3 for the colour pair only (default 0,1,2,3)")
    p.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=True,
                   help="write velodyne scans (default on)")
    p.add_argument("--occluders", action=argparse.BooleanOptionalAction, default=True,
                   help="poles, panels and vans in front of the facades (default on)")
    p.add_argument("--supersample", type=int, default=2,
                   help=f"rays per pixel side, 1..{MAX_SUPERSAMPLE} (default 2)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m sand_jax.data.synthetic --out DIR [--frames N] ...``: bad input is one line on
    stderr and exit status 2, with nothing written."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", args.sequence):
            raise ValueError(f"--sequence must be a plain name like 00, got {args.sequence!r}")
        try:
            cameras = tuple(int(c) for c in args.cameras.split(","))
        except ValueError:
            raise ValueError(f"--cameras must be numbers 0-3 like 2,3, got {args.cameras!r}") from None
        seq_dir = os.path.join(args.out, "sequences", args.sequence)
        # Everything the writer refuses (frames, speed, size, cameras, supersample, and a
        # destination that is a file, under one, or already holds the sequence or its poses:
        # never overwritten) is refused before its first file is written.
        gt = write_synthetic_kitti_route(
            args.out, sequence=args.sequence, n_frames=args.frames, image_hw=args.size, speed=args.speed,
            seed=args.seed, cameras=cameras, lidar=args.lidar, with_occluders=args.occluders,
            supersample=args.supersample,
        )
    except ValueError as e:
        parser.error(str(e))
    except OSError as e:  # e.g. the disk filled up mid-way
        parser.error(f"cannot write {e.filename or args.out}: {e.strerror or e}")
    length = float(np.linalg.norm(np.diff(gt.poses[:, [0, 2], 3], axis=0), axis=1).sum())
    turns = sum(1 for k, s in enumerate(gt.route) if s[0] == "turn" and route_length(gt.route[:k]) < length)
    print(f"wrote {seq_dir}: {args.frames} frames, {length:.1f} m with {turns} turns, cameras "
          f"{','.join(map(str, sorted(set(cameras))))}{', velodyne' if args.lidar else ''}; poses in "
          f"{os.path.join(args.out, 'poses', args.sequence + '.txt')}")
    return 0
