"""Stereo visual odometry on KITTI odometry sequences: SAND models against ORB and SIFT
(paper section 5.4, table 5, with a VO front end in place of S-PTAM).

    python -m eval.odometry [MODEL ...] --kitti-root DIR [--sequences 00 02] [--out DIR]
        [--frames N] [--detector orb|gftt] [--max-keypoints 1000] [--window 1] [--subpixel]
        [--segment-lengths 100,200,...,800] [--no-random-init] [--no-baselines]

Without KITTI at hand, ``python -m sand_jax.data.synthetic --out DIR [--frames N]`` writes a
long synthetic sequence with exact poses in this layout (a drive through streets with turns).

Every method runs the same pipeline (:func:`sand_jax.odometry.run`) on the same keypoints:
only the descriptor differs (ORB and SIFT from :mod:`sand_jax.evaluation.baselines`, compared by Hamming
and Euclidean distance; SAND models sampled bilinearly from their dense maps). Cameras 2 and 3
(colour) are used, or the grey 0 and 1 where the colour folders do not exist (``--cameras``).

Metrics against ``poses/XX.txt`` (cam0; the left camera's estimate is carried into cam0 by the
calibration), computed with the ``evo`` package: APE, the RMSE of the position error after an
SE(3) Umeyama alignment (no scale: stereo has metric scale; where evo finds that alignment
degenerate, a straight or static path, the same minimum in closed form, :func:`se3_ape_rmse`,
marked ``*`` in the table), and RPE over consecutive frames
(RMSE of the relative translation error, m, and rotation angle, degrees). KITTI's devkit errors
(:func:`sand_jax.odometry.kitti_errors`, translation % and rotation deg / 100 m over segments of
100..800 m; ``--segment-lengths`` for sequences shorter than 100 m, and the lengths are written
next to the numbers). A sequence without a poses file gives trajectories without metrics (said
on stderr and in the outputs).

Writes into ``--out``: ``odometry.json`` (per method and sequence: ``ape_rmse_m`` (evo's),
``ape_se3_rmse_m`` (the closed-form minimum, also where evo's is null),
``rpe_trans_m``, ``rpe_rot_deg``, ``kitti_t_err_pct``, ``kitti_r_err_deg_per_100m``,
``tracked_frames``, ``frames``, frames/s and the time shares), ``odometry.md`` (the table),
``odometry_<seq>.png`` (top view, x-z, of every trajectory and the ground truth) and
``trajectories/<method>_<seq>.txt`` (KITTI format, cam0, for ``evo_ape kitti`` and the devkit).

Failures (docs/reliability.md): bad input (a layout, a calibration that is not text or gives an
implausible rig, left and right images or frames of different sizes, a bound exceeded, labels
that collide, an ``--out`` whose files cannot be written) is one line and exit status 2 before
any method runs. A method's own failure degrades that method only: a metric that cannot be
computed (a method that raises, an estimate that is not finite) is NA in the table and ``null``
in the JSON with its reason under ``na_reasons``; every other number is written. Where evo's
alignment is degenerate (the ground truth is straight or static, the estimate never moves, two
frames) ``ape_rmse_m`` is ``null`` with that reason and the table shows ``ape_se3_rmse_m``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import importlib.util
import math
import os
import re
import sys
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from eval import common
from sand_jax import odometry
from sand_jax.evaluation import baselines
from sand_jax.models import MODEL_HELP
from sand_jax.data import formats
from sand_jax.data.record import DataError

HEADERS = ["method", "seq", "frames", "tracked", "APE m", "RPE m", "RPE deg", "KITTI t %",
           "KITTI r deg/100m", "frames/s", "descriptor share"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.odometry",
        description="Stereo visual odometry on KITTI sequences: SAND models vs ORB and SIFT.",
    )
    p.add_argument("models", nargs="*", metavar="MODEL",
                   help="[LABEL=]" + MODEL_HELP + " "
                        "(labels must differ from each other and from the baselines ORB and SIFT)")
    p.add_argument("--kitti-root", required=True,
                   help="KITTI odometry root (sequences/, poses/); python -m sand_jax.data.synthetic "
                        "--out DIR writes a synthetic one")
    p.add_argument("--sequences", nargs="+", default=["00"], help="sequence names (default 00)")
    p.add_argument("--cameras", default="auto",
                   help="left,right camera numbers, e.g. 2,3 (default auto: 2,3, else 0,1)")
    p.add_argument("--frames", type=int, default=0, help="first N frames of each sequence (0: all)")
    p.add_argument("--detector", choices=("orb", "gftt"), default="orb",
                   help="keypoints of every method (default orb: oriented FAST)")
    p.add_argument("--max-keypoints", type=int, default=1000,
                   help=f"keypoints per image, 8..{odometry.MAX_KEYPOINTS} (default 1000)")
    p.add_argument("--window", type=int, default=1,
                   help=f"frames of the local refinement, 1..{odometry.MAX_WINDOW} (default 1: none)")
    p.add_argument("--subpixel", action="store_true",
                   help="refine keypoints with cv2.cornerSubPix (every method alike)")
    p.add_argument("--ransac-threshold", type=float, default=2.0, help="PnP inlier threshold, px (default 2)")
    p.add_argument("--segment-lengths", default=None,
                   help="KITTI error segment lengths in m, finite and positive, comma-separated "
                        "(default the devkit's 100..800)")
    p.add_argument("--random-init", action=argparse.BooleanOptionalAction, default=True,
                   help="add the network with random weights (default on, when models are given)")
    p.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                   help="add ORB and SIFT (default on; --no-baselines to switch off)")
    p.add_argument("--out", default=None, help="write odometry.json/.md, PNGs and trajectories here")
    return p


class _Sequence:
    def __init__(self, name: str, left: list[str], right: list[str], rig: odometry.StereoRig,
                 gt: np.ndarray | None, cameras: tuple[int, int]):
        self.name, self.left, self.right, self.rig, self.gt, self.cameras = name, left, right, rig, gt, cameras

    def frames(self):
        for a, b in zip(self.left, self.right):
            yield formats.read_image(a), formats.read_image(b)


def _pngs(folder: str) -> list[str]:
    try:
        names = os.listdir(folder)
    except OSError as e:
        raise common.EvalError(f"cannot list {folder}: {e.strerror}") from None
    return sorted(os.path.join(folder, n) for n in names if n.lower().endswith(".png"))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: str) -> tuple[int, int]:
    """``(H, W)`` of a PNG file from its header (24 bytes read), or an EvalError naming it."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise common.EvalError(f"cannot read image {path}: {e.strerror}") from None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise common.EvalError(f"{path}: not a PNG image (bad or truncated header)")
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def _check_sizes(name: str, left: list[str], right: list[str]) -> tuple[int, int]:
    """Every left and right image of a sequence has one size (read from the PNG headers, so
    that a mismatch is refused before any method runs, not in the middle of the first)."""
    first = png_size(left[0])
    for a, b in zip(left, right):
        ha, hb = png_size(a), png_size(b)
        if ha != hb:
            raise common.EvalError(
                f"sequence {name}: {a} is {ha[0]}x{ha[1]} but {b} is {hb[0]}x{hb[1]}: "
                "left and right images must have one size (a rectified pair)")
        if ha != first:
            raise common.EvalError(
                f"sequence {name}: {a} is {ha[0]}x{ha[1]} but {left[0]} is {first[0]}x{first[1]}: "
                "every frame of a sequence must have one size")
    return first


def _read_text_file(reader, path: str):
    """``reader(path)`` with a file that is not UTF-8 text, or cannot be read, as an EvalError
    naming it (DataError, the readers' own, passes through to the one-line handler)."""
    try:
        return reader(path)
    except UnicodeDecodeError as e:
        raise common.EvalError(
            f"{path}: not a text file (byte {e.object[e.start:e.start + 1]!r} at offset {e.start} is not UTF-8)"
        ) from None
    except OSError as e:
        raise common.EvalError(f"cannot read {path}: {e.strerror}") from None


def _open_sequence(root: str, name: str, cameras: str, n_frames: int) -> _Sequence:
    """Checks one sequence's layout (before anything is run or written)."""
    seq_dir = os.path.join(root, "sequences", name)
    if not os.path.isdir(seq_dir):
        raise common.EvalError(f"missing sequence folder: {seq_dir}")
    if cameras == "auto":
        pair = next(((l, r) for l, r in ((2, 3), (0, 1))
                     if all(os.path.isdir(os.path.join(seq_dir, f"image_{c}")) for c in (l, r))), None)
        if pair is None:
            raise common.EvalError(
                f"missing camera folders in {seq_dir}: need image_2 and image_3, or image_0 and image_1")
    else:
        try:
            pair = tuple(int(c) for c in cameras.split(","))
            if len(pair) != 2 or not all(0 <= c <= 3 for c in pair) or pair[0] == pair[1]:
                raise ValueError
        except ValueError:
            raise common.EvalError(
                f"--cameras must be two different numbers 0-3 like 2,3, got {cameras!r}") from None
        for c in pair:
            if not os.path.isdir(os.path.join(seq_dir, f"image_{c}")):
                raise common.EvalError(f"missing camera folder: {os.path.join(seq_dir, f'image_{c}')}")
    left, right = (_pngs(os.path.join(seq_dir, f"image_{c}")) for c in pair)
    if not left:
        raise common.EvalError(f"no PNG images in {os.path.join(seq_dir, f'image_{pair[0]}')}")
    if len(left) != len(right):
        raise common.EvalError(
            f"sequence {name}: image_{pair[0]} has {len(left)} images but image_{pair[1]} has {len(right)}"
        )
    if [os.path.basename(p) for p in left] != [os.path.basename(p) for p in right]:
        raise common.EvalError(f"sequence {name}: image_{pair[0]} and image_{pair[1]} disagree on frame names")
    calib = _read_text_file(formats.read_kitti_calib, os.path.join(seq_dir, "calib.txt"))
    try:
        rig = odometry.StereoRig.from_projections(calib[f"P{pair[0]}"], calib[f"P{pair[1]}"])
    except ValueError as e:
        raise common.EvalError(f"{os.path.join(seq_dir, 'calib.txt')}: {e}") from None
    pose_path = os.path.join(root, "poses", f"{name}.txt")
    gt = None
    if os.path.isfile(pose_path):
        gt = _read_text_file(formats.read_kitti_poses, pose_path)
        if len(gt) != len(left):
            raise common.EvalError(f"{pose_path} has {len(gt)} poses for {len(left)} frames of sequence {name}")
    if n_frames:
        left, right = left[:n_frames], right[:n_frames]
        gt = None if gt is None else gt[:n_frames]
    if len(left) < 2:
        raise common.EvalError(f"sequence {name}: need at least 2 frames, got {len(left)}")
    _check_sizes(name, left, right)
    return _Sequence(name, left, right, rig, gt, pair)


def _lengths(arg: str | None) -> tuple[float, ...]:
    if arg is None:
        return odometry.KITTI_LENGTHS
    try:
        values = tuple(float(v) for v in arg.split(","))
        if not values or not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError
    except ValueError:
        raise common.EvalError(
            f"--segment-lengths must be finite positive numbers like 100,200, got {arg!r}") from None
    return values


def evo_errors(gt: np.ndarray, est: np.ndarray) -> tuple[dict[str, float | None], dict[str, str]]:
    """APE (SE(3)-aligned position RMSE, m) and RPE over consecutive frames (RMSE of the
    translation, m, and of the rotation angle, degrees), computed by ``evo``.

    Args:
      gt, est: ``(N, 4, 4)`` poses ``t -> 0``, finite and rigid (else a ValueError).

    Returns:
      ``({'ape_rmse_m', 'rpe_trans_m', 'rpe_rot_deg'}, reasons)``: a metric evo cannot compute
      is None and ``reasons[metric]`` says why (APE where Umeyama's alignment is degenerate: a
      straight or static ground truth, a static estimate, two frames). RPE needs no alignment.
    """
    try:
        from evo.core import geometry, metrics
        from evo.core.trajectory import PosePath3D
    except ImportError:
        raise common.EvalError("the metrics need the evo package: pip install -e '.[odometry]'") from None
    gt = odometry.check_poses(gt, "ground-truth poses")
    est = odometry.check_poses(est, "estimated poses")
    if gt.shape != est.shape:
        raise ValueError(f"evo_errors: {len(gt)} ground-truth poses but {len(est)} estimated")
    ref = PosePath3D(poses_se3=list(gt))
    traj = PosePath3D(poses_se3=list(est))
    out: dict[str, float | None] = {"ape_rmse_m": None}
    reasons: dict[str, str] = {}
    aligned = copy.deepcopy(traj)
    try:
        aligned.align(ref, correct_scale=False)
    except geometry.GeometryException as e:
        reasons["ape_rmse_m"] = (f"no SE(3) alignment ({e}): the ground truth or the estimate is "
                                 "straight, static or two frames long")
    else:
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, aligned))
        out["ape_rmse_m"] = float(ape.get_statistic(metrics.StatisticsType.rmse))
    # RPE compares relative motions, which a global rigid alignment does not change.
    for key, relation in (("rpe_trans_m", metrics.PoseRelation.translation_part),
                          ("rpe_rot_deg", metrics.PoseRelation.rotation_angle_deg)):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, traj))
        out[key] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    for key, value in out.items():
        if value is not None and not math.isfinite(value):  # never a number from non-finite data
            out[key], reasons[key] = None, f"evo returned {value}"
    return out, reasons


def se3_ape_rmse(gt: np.ndarray, est: np.ndarray) -> float:
    """The RMSE (m) of ``est``'s positions after the rigid motion (rotation and translation, no
    scale) that brings them closest to ``gt``'s, in closed form (Umeyama 1991 without scale).

    Umeyama's minimum over SE(3) is ``var(gt) + var(est) - 2 (d1 + d2 + s d3)``, with ``d`` the
    singular values of the positions' cross-covariance and ``s`` the sign of
    ``det(U) det(V)``. evo refuses the alignment where that covariance has rank below 2 (a
    straight or static path, two frames): the rotation about the path's axis is then free,
    but the minimum is the same for every choice of it (``d3 = 0``), so the error is still
    defined. This returns it there too: where evo aligns, the same number.

    Args:
      gt, est: ``(N, 4, 4)`` poses ``t -> 0``, finite (their positions are compared).
    """
    y = np.asarray(gt, np.float64)[:, :3, 3]
    x = np.asarray(est, np.float64)[:, :3, 3]
    if y.shape != x.shape or len(y) < 1 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"se3_ape_rmse: needs finite positions of one shape, got {y.shape} and {x.shape}")
    y, x = y - y.mean(0), x - x.mean(0)
    u, d, vt = np.linalg.svd(y.T @ x / len(y))
    s = 1.0 if np.linalg.det(u) * np.linalg.det(vt) >= 0 else -1.0
    mse = np.mean(np.sum(y * y, 1)) + np.mean(np.sum(x * x, 1)) - 2.0 * (d[0] + d[1] + s * d[2])
    return float(math.sqrt(max(mse, 0.0)))  # >= 0 up to rounding


def _top_view(path: str, title: str, gt: np.ndarray | None, trajectories: dict[str, np.ndarray]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="black", lw=2.0, label="ground truth")
    for label, poses in trajectories.items():
        if np.all(np.isfinite(poses[:, :3, 3])):
            ax.plot(poses[:, 0, 3], poses[:, 2, 3], lw=1.2, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    common.write_atomically(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _describers(args, models) -> list[odometry.Describer]:
    out: list[odometry.Describer] = []
    for m in models:
        out.append(odometry.DenseDescriber(functools.partial(common.dense, m), name=m.label))
    if args.baselines:
        out += [baselines.ORB(), baselines.SIFT()]
    return out


def _safe(label: str) -> str:
    return common.safe_name(label)


def check_labels(labels: Sequence[str], baselines_on: bool) -> None:
    """Labels must be unique, and so must the trajectory files they name: a model labelled
    ``ORB=...`` would otherwise be overwritten by the ORB baseline in the JSON and in
    ``trajectories/ORB_<seq>.txt``."""
    common.check_labels(labels, reserved=("ORB", "SIFT") if baselines_on else (),
                        files="trajectories/{label}_<seq>.txt")


def _destinations(out: str, sequences: Sequence[_Sequence], labels: Sequence[str]) -> list[str]:
    """Every file the run writes under ``out``, checked before any method runs: none may be a
    folder (or under a file), and no two may be one file (resolved paths)."""
    common.check_out(out)
    paths = [os.path.join(out, "odometry.json"), os.path.join(out, "odometry.md")]
    for s in sequences:
        paths.append(os.path.join(out, f"odometry_{s.name}.png"))
        paths += [os.path.join(out, "trajectories", f"{_safe(label)}_{s.name}.txt") for label in labels]
    traj_dir = os.path.join(out, "trajectories")
    if os.path.exists(traj_dir) and not os.path.isdir(traj_dir):
        raise common.EvalError(f"--out {out}: {traj_dir} exists and is not a folder")
    if os.path.isdir(traj_dir) and not os.access(traj_dir, os.W_OK | os.X_OK):
        raise common.EvalError(f"--out {out}: {traj_dir} is not writable")
    if os.path.isdir(out) and not os.access(out, os.W_OK | os.X_OK):
        raise common.EvalError(f"--out {out}: not writable")
    resolved: dict[str, str] = {}
    for path in paths:
        if os.path.isdir(path):
            raise common.EvalError(f"--out {out}: {path} is a folder, where a result file is to be written")
        real = os.path.normcase(os.path.realpath(path))
        if real in resolved:
            raise common.EvalError(f"--out {out}: {resolved[real]} and {path} are one file")
        resolved[real] = path
    return paths


NA_METRICS = ("ape_rmse_m", "ape_se3_rmse_m", "rpe_trans_m", "rpe_rot_deg", "kitti_t_err_pct",
              "kitti_r_err_deg_per_100m")
# The table's mark of an APE that evo could not align (the closed-form minimum, se3_ape_rmse).
CLOSED_FORM_MARK = "*"


def _ape_cell(row: dict[str, Any], f) -> str:
    """evo's APE, or where evo could not align the closed-form one marked
    :data:`CLOSED_FORM_MARK` (the table's note says so), or NA."""
    if row.get("ape_rmse_m") is not None or row.get("ape_se3_rmse_m") is None:
        return f(row.get("ape_rmse_m"))
    return f(row["ape_se3_rmse_m"]) + CLOSED_FORM_MARK


def _metrics(gt: np.ndarray, est: np.ndarray, lengths: tuple[float, ...]) -> tuple[dict[str, Any], dict[str, str]]:
    """One method's metrics on one sequence; a metric that cannot be computed is None with its
    reason (the method degrades, the command goes on)."""
    values: dict[str, Any] = {k: None for k in NA_METRICS}
    values["kitti_segments"] = 0
    if not np.all(np.isfinite(est)):
        bad = int(np.argmin(np.all(np.isfinite(est), axis=(1, 2))))
        return values, {k: f"the estimate is not finite from frame {bad}" for k in NA_METRICS}
    try:
        evo, reasons = evo_errors(gt, est)
    except ValueError as e:
        return values, {k: str(e) for k in NA_METRICS}
    values.update(evo)
    # The same error where evo's alignment is degenerate (O7: a straight estimate was NA where
    # a noisier one of the same drive had a number): the better the estimate, never the less
    # reported. ape_rmse_m stays evo's; the table shows this one, marked, where evo's is NA.
    values["ape_se3_rmse_m"] = se3_ape_rmse(gt, est)
    if values["ape_rmse_m"] is None and "ape_rmse_m" in reasons:
        reasons["ape_rmse_m"] += "; ape_se3_rmse_m holds the minimum over rigid alignments, in closed form"
    try:
        k = odometry.kitti_errors(gt, est, lengths=lengths)
    except ValueError as e:
        reasons.update(kitti_t_err_pct=str(e), kitti_r_err_deg_per_100m=str(e))
    else:
        if k is None:
            seg = ",".join(f"{v:g}" for v in lengths)
            reasons.update(kitti_t_err_pct=f"no segment of {seg} m in the sequence",
                           kitti_r_err_deg_per_100m=f"no segment of {seg} m in the sequence")
        else:
            values.update(kitti_t_err_pct=k["t_err_pct"], kitti_r_err_deg_per_100m=k["r_err_deg_per_100m"],
                          kitti_segments=k["segments"])
    return values, reasons


@common.cli("eval.odometry")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_model_args(args.models)  # the MODEL strings first: nothing slow before them
    if args.frames < 0 or args.frames == 1:
        raise common.EvalError(f"--frames must be 0 (all) or >= 2, got {args.frames}")
    if not 8 <= args.max_keypoints <= odometry.MAX_KEYPOINTS:
        raise common.EvalError(f"--max-keypoints must be 8..{odometry.MAX_KEYPOINTS}, got {args.max_keypoints}")
    if not 1 <= args.window <= odometry.MAX_WINDOW:
        raise common.EvalError(f"--window must be 1..{odometry.MAX_WINDOW}, got {args.window}")
    if not (math.isfinite(args.ransac_threshold) and args.ransac_threshold > 0):
        raise common.EvalError(f"--ransac-threshold must be a finite number > 0, got {args.ransac_threshold}")
    lengths = _lengths(args.segment_lengths)
    if not os.path.isdir(args.kitti_root):
        raise common.EvalError(f"--kitti-root: no such folder {args.kitti_root}")
    for name in args.sequences:
        if not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*", name):
            raise common.EvalError(f"--sequences: {name!r} is not a plain sequence name like 00")
    if len(set(args.sequences)) < len(args.sequences):
        raise common.EvalError(f"--sequences names a sequence twice: {' '.join(args.sequences)}")
    common.check_out(args.out)
    sequences = [_open_sequence(args.kitti_root, s, args.cameras, args.frames) for s in args.sequences]
    # Labels given as LABEL=MODEL are checked before the (slow) loading; all of them after it.
    check_labels([a.partition("=")[0] for a in args.models if "=" in a], args.baselines)
    models = common.load_models(args.models)
    extra = common.random_init_models(models) if (args.random_init and models) else []
    describers = _describers(args, models + extra)
    if not describers:
        raise common.EvalError("nothing to evaluate: give a MODEL or leave --baselines on")
    check_labels([m.label for m in models + extra], args.baselines)
    if args.out:
        _destinations(args.out, sequences, [d.name for d in describers])
    config = odometry.VOConfig(
        detector=args.detector, max_keypoints=args.max_keypoints, window=args.window,
        ransac_threshold=args.ransac_threshold, subpixel=args.subpixel,
    )
    # Checked now: the metrics come after the long runs.
    if any(s.gt is not None for s in sequences) and importlib.util.find_spec("evo") is None:
        raise common.EvalError("the metrics need the evo package: pip install evo")
    for s in sequences:
        if s.gt is None:
            pose_path = os.path.join(args.kitti_root, "poses", s.name + ".txt")
            print(f"note: sequence {s.name} has no poses file ({pose_path}): "
                  "trajectories are written without metrics", file=sys.stderr)

    results: dict[str, dict[str, Any]] = {}
    estimates: dict[str, dict[str, np.ndarray]] = {s.name: {} for s in sequences}
    rows = []
    f = lambda v, digits=3: common.fmt(v, digits)  # noqa: E731
    for d in describers:
        results[d.name] = {}
        for s in sequences:
            try:
                traj = odometry.run(s.frames(), s.rig, d, config)
            except DataError:
                raise  # a frame that cannot be read is the data's problem, not this method's: one line
            except (common.EvalError, ValueError, FloatingPointError, np.linalg.LinAlgError, cv2.error) as e:
                # This method failed on this sequence; the others' results are still written.
                reason = " ".join(f"{type(e).__name__}: {e}".split())
                print(f"{d.name} {s.name}: failed ({reason}); its metrics are NA", file=sys.stderr)
                results[d.name][s.name] = {"frames": len(s.left), "failed": reason,
                                           **{k: None for k in NA_METRICS},
                                           "na_reasons": {k: reason for k in NA_METRICS}}
                rows.append([d.name, s.name, str(len(s.left)), "NA", *["NA"] * 5, "NA", "NA"])
                continue
            est = odometry.change_frame(traj.poses, s.rig.left_from_reference)  # left camera -> cam0
            estimates[s.name][d.name] = est
            n = len(est)
            t = traj.timings
            row: dict[str, Any] = {
                "frames": n, "tracked_frames": int(traj.tracked.sum()),
                "lost_frames": np.flatnonzero(~traj.tracked).tolist(),
                **{k: None for k in NA_METRICS}, "kitti_segments": 0,
                "mean_inliers": float(traj.inliers[1:].mean()),
                "mean_stereo_points": float(traj.stereo_points.mean()),
                "frames_per_s": n / t["total"], "seconds": t,
                "descriptor_share": t["describe"] / t["total"],
            }
            if s.gt is not None:
                values, reasons = _metrics(s.gt, est, lengths)
                row.update(values)
                if reasons:
                    row["na_reasons"] = reasons
                    by_reason: dict[str, list[str]] = {}
                    for key, why in reasons.items():
                        by_reason.setdefault(why, []).append(key)
                    said = "; ".join(f"{', '.join(keys)}: {why}" for why, keys in by_reason.items())
                    print(f"{d.name} {s.name}: NA {said}", file=sys.stderr)
            results[d.name][s.name] = row
            rows.append([d.name, s.name, str(n), str(row["tracked_frames"]), _ape_cell(row, f),
                         f(row["rpe_trans_m"]), f(row["rpe_rot_deg"]), f(row["kitti_t_err_pct"], 2),
                         f(row["kitti_r_err_deg_per_100m"], 2), f(row["frames_per_s"], 2),
                         f"{100 * row['descriptor_share']:.0f} %"])
            print(f"{d.name} {s.name}: {row['tracked_frames']}/{n} frames tracked", file=sys.stderr)

    seg = ",".join(f"{v:g}" for v in lengths)
    title = (f"stereo VO, {args.detector} keypoints ({args.max_keypoints} per image), window {args.window}; "
             f"APE after SE(3) alignment and RPE (1 frame) by evo; KITTI errors over {seg} m segments "
             "(NA: not computable, the reason in odometry.json's na_reasons, or no poses; "
             f"APE{CLOSED_FORM_MARK}: evo's alignment is degenerate on a straight or static path, the same minimum "
             "over rigid alignments in closed form, ape_se3_rmse_m)")
    print(title)
    print(common.text_table(HEADERS, rows))
    info = {"kitti_root": args.kitti_root, "segment_lengths_m": list(lengths),
            "config": dataclasses.asdict(config),
            "sequences": {s.name: {"frames": len(s.left), "cameras": list(s.cameras),
                                   "poses": s.gt is not None, "baseline_m": s.rig.baseline}
                          for s in sequences},
            "models": common.model_info(models + extra), "results": results}
    md = ["# Stereo visual odometry", "", title, "", common.markdown_table(HEADERS, rows), ""]
    missing = [s.name for s in sequences if s.gt is None]
    if missing:
        md += [f"Sequences without poses (no metrics): {', '.join(missing)}.", ""]
    written = common.write_outputs(args.out, "odometry", info, "\n".join(md))
    if args.out:
        traj_dir = os.path.join(args.out, "trajectories")
        try:
            os.makedirs(traj_dir, exist_ok=True)
            for s in sequences:
                png = os.path.join(args.out, f"odometry_{s.name}.png")
                _top_view(png, f"sequence {s.name} (top view)", s.gt, estimates[s.name])
                written.append(png)
                for label, est in estimates[s.name].items():
                    path = os.path.join(traj_dir, f"{_safe(label)}_{s.name}.txt")
                    common.write_atomically(path, lambda tmp, est=est: formats.write_kitti_poses(tmp, est))
                    written.append(path)
        except OSError as e:
            raise common.EvalError(f"cannot write to --out {args.out}: {e}") from None
    common.report_written(written)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
