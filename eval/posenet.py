"""PoseNet runs (``python -m train.posenet``) on the test split of their scene.

    python -m eval.posenet RUN [MORE ...] [--data-root DIR] [--out DIR]

Each ``[LABEL=]RUN`` predicts the pose of every test image of its scene (the run's own scene
folder, or ``--data-root``, resized to the run's image size); the table gives the median and
mean position error (m, the scene's unit) and rotation error (degrees, ``2 acos |<q, q_hat>|``).
Runs on SAND features are compared with the raw-image regressor (``--features none``) among
the RUNs trained alike (the same scene, image size, regressor, steps, batch, learning rate and
beta; the first raw run otherwise, flagged ``not alike``): ``pos / raw`` and ``rot / raw`` are the
ratios of the medians (below 1: better than raw images).

Prints the table; ``--out DIR`` writes ``posenet.json`` (with every prediction), ``posenet.md``
and ``posenet_positions.png``: per run, predicted against true test camera positions from above
(the two world axes along which the true positions spread most).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eval import common
from sand_jax.data import cambridge
from sand_jax.heads import posenet
from sand_jax.models import split_label

ALIKE = ("scene", "image_hw", "blocks", "width", "steps", "batch_size", "learning_rate", "beta", "seed")
HEADERS = ["run", "features", "fine-tuned", "step", "median pos m", "median rot deg", "mean pos m", "mean rot deg",
           "pos / raw", "rot / raw"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.posenet",
                                description="PoseNet runs on their scene's test split, against the raw-image regressor.")
    p.add_argument("runs", nargs="+", metavar="RUN", help="[LABEL=]train.posenet run directory or checkpoint step folder")
    p.add_argument("--data-root", default=None, help="the Cambridge-layout scene folder (default: each run's own)")
    p.add_argument("--out", default=None, help="write posenet.json/.md and posenet_positions.png here")
    return p


def load(arg: str) -> tuple[str, posenet.PoseRun]:
    label, spec = split_label(arg)  # an empty LABEL is refused, not defaulted
    if not spec.strip():
        raise common.EvalError(f"{arg!r}: empty RUN")
    if not Path(spec).exists():
        raise common.EvalError(f"{spec}: no such run directory")
    return label or Path(spec).absolute().name, posenet.load_run(spec)


def scene_of(run: posenet.PoseRun, data_root: str | None) -> Path:
    root = Path(data_root) if data_root else (Path(run.config["scene"]) if run.config.get("scene") else None)
    if root is None or not root.is_dir():
        raise common.EvalError(f"the run's scene folder {root} is not there; give --data-root DIR")
    return root


def _inputs(run: posenet.PoseRun, images: np.ndarray) -> np.ndarray:
    x = images.astype(np.float32) / 255.0
    if run.model is None:
        return x
    dense = np.concatenate([run.model.dense(x[i:i + 8]) for i in range(0, len(x), 8)])
    if not np.all(np.isfinite(dense)):
        raise common.EvalError("the SAND branch produced non-finite features")
    return dense


def evaluate(label: str, spec_run: posenet.PoseRun, root: Path) -> dict[str, Any]:
    c = spec_run.config
    test = cambridge.read_split(root, "test", image_hw=tuple(c["image_hw"]))
    x_hat, q_hat = posenet.predict(spec_run.head, spec_run.reference, _inputs(spec_run, test.images),
                                   blocks=c["blocks"], width=c["width"])
    dx = posenet.position_error(x_hat, test.positions)
    dq = posenet.rotation_error_deg(q_hat, test.quaternions)
    return {"label": label, "features": c["features"], "finetune": bool(c["finetune"]), "step": c["step"],
            "scene": str(root.absolute()), "config": {k: c.get(k) for k in ALIKE},
            "median_position_m": float(np.median(dx)), "median_rotation_deg": float(np.median(dq)),
            "mean_position_m": float(np.mean(dx)), "mean_rotation_deg": float(np.mean(dq)), "test_images": len(dx),
            "predicted_positions": x_hat, "predicted_quaternions": q_hat, "true_positions": test.positions}


def compare_to_raw(rows: list[dict[str, Any]]) -> None:
    """Adds ``vs_raw`` (the raw run's label, ratios of the medians, whether trained alike)."""
    raws = [r for r in rows if r["features"] == "none"]
    for r in rows:
        if r["features"] == "none" or not raws:
            continue
        alike = [b for b in raws if {**b["config"], "scene": b["scene"]} == {**r["config"], "scene": r["scene"]}]
        base = (alike or raws)[0]
        r["vs_raw"] = {"raw": base["label"], "alike": bool(alike),
                       "position": r["median_position_m"] / max(base["median_position_m"], 1e-12),
                       "rotation": r["median_rotation_deg"] / max(base["median_rotation_deg"], 1e-12)}


def _row(r: dict[str, Any]) -> list[str]:
    vs = r.get("vs_raw")
    ratio = (lambda k: common.fmt(vs[k], 2) + ("" if vs["alike"] else " (not alike)")) if vs else (lambda k: "-")
    return [r["label"], r["features"], "yes" if r["finetune"] else "no", str(r["step"]),
            common.fmt(r["median_position_m"], 3), common.fmt(r["median_rotation_deg"], 2),
            common.fmt(r["mean_position_m"], 3), common.fmt(r["mean_rotation_deg"], 2), ratio("position"), ratio("rotation")]


def plot_positions(rows: list[dict[str, Any]], path: Path) -> None:
    """Per run, a top view of predicted (colour) and true (black) test positions, joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(n, 4)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(3.6 * cols, 3.4 * ((n + cols - 1) // cols)),
                             squeeze=False)
    for ax, r in zip(axes.ravel(), rows):
        true, pred = np.asarray(r["true_positions"]), np.asarray(r["predicted_positions"])
        a, b = sorted(np.argsort(true.var(0))[-2:])  # the two axes of largest spread: "from above"
        for t, p in zip(true, pred):
            ax.plot([t[a], p[a]], [t[b], p[b]], color="0.75", lw=0.6)
        ax.scatter(true[:, a], true[:, b], s=8, c="k", label="true")
        ax.scatter(pred[:, a], pred[:, b], s=8, c="tab:red", label="predicted")
        ax.set_title(f"{r['label']}\nmedian {r['median_position_m']:.2f} m, {r['median_rotation_deg']:.1f} deg", fontsize=8)
        ax.set_xlabel("xyz"[a]), ax.set_ylabel("xyz"[b])
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as e:
        raise common.EvalError(f"cannot write {path}: {e}") from None
    finally:
        plt.close(fig)


@common.cli("eval.posenet")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common.check_out(args.out)
    loaded = [load(a) for a in args.runs]  # every run is checked before any is evaluated
    roots = [scene_of(run, args.data_root) for _, run in loaded]
    rows = [evaluate(label, run, root) for (label, run), root in zip(loaded, roots)]
    compare_to_raw(rows)
    print(common.text_table(HEADERS, [_row(r) for r in rows]))
    markdown = common.markdown_table(HEADERS, [_row(r) for r in rows])
    written = common.write_outputs(args.out, "posenet", {"runs": rows}, markdown)
    if args.out:
        plot_positions(rows, Path(args.out) / "posenet_positions.png")
        written.append(str(Path(args.out) / "posenet_positions.png"))
        print("wrote " + ", ".join(written))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
