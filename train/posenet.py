"""``python -m train.posenet [--features MODEL] [--finetune] [--beta B] [--data-root DIR] [--workdir DIR] ...``

Trains PoseNet (paper section 5.3; Kendall et al. 2015) on one scene: a ResNet regressor
(:class:`sand_jax.heads.posenet.PoseNet`; ``--blocks 3,4,6,3 --width 64`` is the paper's
ResNet34, the default a small one for CPU runs) of camera position and orientation from the
SAND features of an image, or from the image itself (``--features none``, PoseNet's baseline),
with PoseNet's loss ``||x - x_hat|| + beta ||q - q_hat / |q_hat| ||`` (sign-invariant in q) and
a constant learning rate, as the paper. ``--features`` is any MODEL (:mod:`sand_jax.models`: a
run, a published PyTorch checkpoint, ``init:RUN``, ``random:N[:SEED]``; ``random:N`` alone is
seeded by ``--seed``) or ``none``. The loop (resume from the newest intact checkpoint, metrics,
guards, checkpoints) is :mod:`train.finetune`'s; this module is the task.
Frozen features are computed once for the whole training split (inference-mode batch norm);
``--finetune`` trains the SAND branch too from step ``--finetune-after`` at
``--feature-lr-scale`` times the learning rate (its batch norm keeps its running statistics).
After the last step the regressor's batch-norm statistics are recomputed over the training split
with the final features (``--recompute-bn``, default true; see :func:`recompute_head_stats`).

Data: ``--data-root DIR``, a Cambridge Landmarks scene folder (:mod:`sand_jax.data.cambridge`),
or by default the rendered scene of ``--scene-seed`` (written once in that layout under
``runs/posenet-scenes/``). Every image is resized to ``--image-hw``. Positions are regressed as
offsets from the training split's mean position and orientations from its mean orientation
(both stored with the run), so a zero output is already a pose inside the scene.

The batch of step ``s`` is ``batch_size`` training images drawn without replacement by
``default_rng([seed, s])``: a resumed run (the same command and ``--workdir``) continues
exactly. The run closes with the median position (m) and rotation (deg) errors on the test split
(``RUN/evaluation.json``); ``python -m eval.posenet`` compares runs.

Exit codes: 0 done, 2 bad settings or data (nothing written), 3 the run stopped on a non-finite
loss or non-finite state at a checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax import models
from sand_jax.data import cambridge
from sand_jax.data.record import DataError
from sand_jax.heads import posenet
from train import finetune, rundir
from train.posenet_config import ConfigError, PoseNetConfig, parse_args
from train.rundir import METRICS_FILE, TrainingError  # noqa: F401 (re-exported)

SCENES_DIR = Path("runs") / "posenet-scenes"
FEATURE_CHUNK = 8  # images per forward pass when computing frozen features


# ----------------------------------------------------------------------------------- data


def scene_folder(config: PoseNetConfig) -> Path:
    """Where the rendered scene of ``config`` lives (``--data-root`` when given)."""
    if config.data_root:
        return Path(config.data_root)
    h, w = config.image_hw
    return SCENES_DIR / f"seed{config.scene_seed}-{h}x{w}-{config.n_train}-{config.n_test}"


def load_data(config: PoseNetConfig, log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """``{'train', 'test'}`` :class:`sand_jax.data.cambridge.PoseSplit` of the run's scene.
    The rendered default is written once (into a temporary folder renamed into place, so two
    runs starting together never read half a scene) and then read like any scene folder."""
    root = scene_folder(config)
    if config.data_root:
        if not root.is_dir():
            raise DataError(f"data-root: {root} is not a folder (a Cambridge Landmarks scene folder)")
    elif not (root / "dataset_test.txt").is_file():
        log(f"rendering the PoseNet scene {root} ({config.n_train} + {config.n_test} views, once)")
        splits = cambridge.render_scene(config.scene_seed, image_hw=config.image_hw, n_train=config.n_train,
                                        n_test=config.n_test)
        tmp = root.with_name(root.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        cambridge.write_scene(tmp, splits)
        try:
            os.replace(tmp, root)
        except OSError:  # another run put it there first: the same seed renders the same scene
            shutil.rmtree(tmp, ignore_errors=True)
    return {s: cambridge.read_split(root, s, image_hw=config.image_hw) for s in ("train", "test")}


def reference_pose(positions: np.ndarray, quaternions: np.ndarray) -> dict[str, np.ndarray]:
    """The scene's reference pose: the mean position ``(3,)`` and the normalised mean of the
    quaternions ``(4,)`` after flipping each into the first one's hemisphere (q and -q are one
    rotation; a plain mean of mixed signs could cancel)."""
    q = np.where((quaternions @ quaternions[0] < 0)[:, None], -quaternions, quaternions).mean(0)
    return {"position": positions.mean(0).astype(np.float32), "quaternion": (q / np.linalg.norm(q)).astype(np.float32)}


def batch_indices(config: PoseNetConfig, step: int, n: int) -> np.ndarray:
    """The training images of ``step``: ``batch_size`` of ``n``, without replacement."""
    return np.random.default_rng([config.seed, step]).choice(n, config.batch_size, replace=False)


# ------------------------------------------------------------------------------- features


def load_features(config: PoseNetConfig, key) -> models.Model | None:
    """The SAND branch of ``--features`` (None for ``none``: the raw-image regressor)."""
    return finetune.load_branch(config.features, key, allow_none=True)


def inputs_of(variables: dict | None, images: np.ndarray, group_sizes: tuple[int, ...], l2: bool,
              compiler_options: tuple[tuple[str, Any], ...] = ()) -> np.ndarray:
    """The regressor's inputs for uint8 ``images (N, H, W, 3)``: float32 ``(N, H, W, C)``, the
    SAND features (inference mode) or, without a SAND branch, the images in [0, 1]."""
    x = images.astype(np.float32) / 255.0
    if variables is None:
        return x
    dense = models.jitted_dense(tuple(group_sizes), bool(l2), tuple(compiler_options))
    out, chunk = [], min(FEATURE_CHUNK, len(x))
    for i in range(0, len(x), chunk):
        part = x[i:i + chunk]
        pad = chunk - len(part)  # one compiled shape for every chunk
        full = np.concatenate([part, np.repeat(part[-1:], pad, 0)]) if pad else part
        out.append(np.asarray(dense(variables, full))[:len(part)])
    return np.concatenate(out)


# ------------------------------------------------------------------------------ the steps


def step_key(config: PoseNetConfig) -> PoseNetConfig:
    """``config`` with every field the steps do not depend on at its default (all but the model
    and optim sections and the image size): equal keys, equal compiled steps."""
    keep = {"image_hw"} | set(config.section("model")) | set(config.section("optim"))
    # Bookkeeping of the loop, not of one step; the branch enters the steps through its group
    # sizes and the arrays' shapes, not its name.
    drop = {"steps", "finetune_after", "recompute_bn", "features"}
    return dataclasses.replace(config, **{f.name: f.default for f in dataclasses.fields(config)
                                          if f.name not in keep or f.name in drop})


@dataclasses.dataclass(frozen=True)
class PoseHead(finetune.ConfigHead):
    """The PoseNet regressor as :func:`train.finetune.make_steps` sees it (a
    :class:`train.finetune.Head`), built from a :func:`step_key` config. The batch holds
    ``position (B, 3)``, ``quaternion (B, 4)`` and either ``inputs (B, H, W, C)`` (precomputed
    frozen features, or images in [0, 1]) or uint8 ``images (B, H, W, 3)`` (fine-tuning); the
    state holds the scene's ``reference`` pose."""

    config: PoseNetConfig

    @property
    def finetunes(self) -> bool:
        return self.config.finetune

    @functools.cached_property
    def net(self) -> posenet.PoseNet:
        return posenet.PoseNet(self.config.blocks, self.config.width)

    def init(self, key, n_channels: int) -> dict:
        h, w = self.config.image_hw
        return _init_head(self.net, h, w, n_channels)(key)

    def images(self, batch):
        return batch["images"].astype(jnp.float32) / 255.0

    def loss(self, params, batch_stats, inputs, batch, state):
        out, updates = self.net.apply({"params": params, "batch_stats": batch_stats}, inputs, train=True,
                                      mutable=["batch_stats"])
        reference = state["reference"]
        x_hat, q_hat = posenet.split_output(out, reference["position"], reference["quaternion"])
        loss, terms = posenet.pose_loss(x_hat, q_hat, batch["position"], batch["quaternion"], beta=self.config.beta)
        return loss, (terms, updates["batch_stats"])


@functools.lru_cache(maxsize=8)
def _init_head(net: posenet.PoseNet, h: int, w: int, n_channels: int):
    # XLA's cheap backend passes compile the random draws in a fraction of the time (their
    # values are integer hashing and one scaling, the same either way).
    @functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0,
                                                  "xla_llvm_disable_expensive_passes": True})
    def init(key):
        return net.init(key, jnp.zeros((1, h, w, n_channels), jnp.float32), train=False)

    return init


def make_steps(config: PoseNetConfig, group_sizes: tuple[int, ...] = (), l2_normalize: bool = False,
               compiler_options: tuple[tuple[str, Any], ...] = ()):
    """``(init_state, frozen_step, finetune_step)`` of :func:`train.finetune.make_steps` for this
    config's regressor; ``init_state(key, sand_variables, {'reference': ...})``."""
    return finetune.make_steps(PoseHead(step_key(config)), tuple(group_sizes), bool(l2_normalize),
                               tuple(compiler_options))


def bn_order(config: PoseNetConfig, n: int) -> np.ndarray:
    """The order of the training images in which :func:`recompute_head_stats` batches them (a
    stream of its own: ``[seed, steps, 1]`` is no step's batch)."""
    return np.random.default_rng([config.seed, config.steps, 1]).permutation(n)


def recompute_head_stats(state: dict, config: PoseNetConfig, train, inputs: np.ndarray | None, group_sizes, l2: bool,
                         compiler_options: tuple[tuple[str, Any], ...] = ()) -> tuple[dict, float]:
    """``state`` with the regressor's batch-norm statistics replaced by those of the whole
    training split (:func:`sand_jax.heads.posenet.recompute_batch_stats`, in batches of
    ``batch_size``), its inputs being the features of the state's own SAND branch (``inputs``
    when given: the frozen features). Also returns the mean relative difference between the
    running averages it replaces and the recomputed statistics.

    Why: a fine-tuned SAND branch moves its features every step (8 steps at 1e-4 moved the
    default run's by 23 %), while the running averages (momentum 0.9) are a mean over the features
    of the last ~10 steps: evaluated with them, the regressor's inputs are normalised off-centre
    (docs/posenet.md: 0.49 m with the running averages, 0.37 m with recomputed statistics)."""
    if inputs is None:
        inputs = inputs_of(state.get("variables"), train.images, group_sizes, l2, compiler_options)
    head = posenet.recompute_batch_stats(state["head"], inputs, blocks=config.blocks, width=config.width,
                                         batch_size=config.batch_size, order=bn_order(config, len(inputs)))
    gaps = []
    for old, new in zip(jax.tree.leaves(state["head"]["batch_stats"]), jax.tree.leaves(head["batch_stats"])):
        old, new = np.asarray(old, np.float64), np.asarray(new, np.float64)
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite statistics: the checkpoint refuses them
            gaps.append(float(np.linalg.norm(old - new) / max(np.linalg.norm(new), 1e-12)))
    return {**state, "head": head}, float(np.mean(gaps))


# -------------------------------------------------------------------------------- the task


class PoseNetTask(finetune.Task):
    """A ``train.posenet`` run for :func:`train.finetune.train`."""

    kind = "posenet"
    what = "a train.posenet config"
    shown = ("loss", "position", "orientation")

    def __init__(self, config: PoseNetConfig, data: dict[str, Any], branch: models.Model | None, scene: str,
                 compiler_options: tuple[tuple[str, Any], ...] = ()) -> None:
        train = data["train"]
        reference = reference_pose(train.positions, train.quaternions)
        super().__init__(config, PoseHead(step_key(config)), branch,
                         finetune_from=config.finetune_after if config.finetune else config.steps,
                         stored={"scene": scene},
                         extra_state={"reference": {k: jnp.asarray(v, jnp.float32) for k, v in reference.items()}})
        self.data, self.train = data, train
        self.positions, self.quaternions = train.positions.astype(np.float32), train.quaternions.astype(np.float32)
        self.compiler_options = tuple(compiler_options)
        self.inputs: np.ndarray | None = None
        self.seconds_features = 0.0
        self.bn_gap: float | None = None

    def describe(self) -> str:
        c = self.config
        return (f"PoseNet (blocks {','.join(map(str, c.blocks))}, width {c.width}) on {finetune.describe_branch(self.branch)}, "
                f"{len(self.train.names)} training images {c.image_hw[0]}x{c.image_hw[1]}, beta {c.beta}")

    def prepare(self, start: int) -> None:
        if start < self.finetune_from:
            # Frozen steps remain: the features of the run's starting SAND branch, computed once.
            t = time.perf_counter()
            variables = self.branch.variables if self.branch is not None else None
            self.inputs = inputs_of(variables, self.train.images, *finetune.branch_groups(self.branch),
                                    self.compiler_options)
            self.seconds_features = time.perf_counter() - t

    def batch(self, step: int, phase: str):
        idx = batch_indices(self.config, step, len(self.train.names))
        batch = {"position": self.positions[idx], "quaternion": self.quaternions[idx]}
        if phase == "frozen":
            return {**batch, "inputs": self.inputs[idx]}, {}
        return {**batch, "images": self.train.images[idx]}, {}

    def at_last_step(self, state: dict, phase: str) -> dict:
        if not self.config.recompute_bn:
            return state
        # Part of the last step: the stored final state carries the recomputed statistics.
        state, self.bn_gap = recompute_head_stats(state, self.config, self.train,
                                                  None if phase == "finetune" else self.inputs,
                                                  *finetune.branch_groups(self.branch), self.compiler_options)
        return state

    def evaluate(self, state: dict, seconds: dict[str, float]) -> dict[str, Any]:
        evaluation = evaluate(state, self.config, *finetune.branch_groups(self.branch),
                              self.data["test"], self.compiler_options)
        evaluation["seconds"] = {"features": self.seconds_features, **seconds}
        if self.bn_gap is not None:  # None on a resumed finished run: its stored state already has them
            evaluation["bn_recomputed_relative_change"] = self.bn_gap
        return evaluation


def default_workdir(config: PoseNetConfig) -> Path:
    name = "raw" if config.raw else ("random" + config.features[7:] if config.features.startswith("random:")
                                     else Path(config.features).name)
    return Path("runs") / f"posenet-{name}{'-ft' if config.finetune else ''}-{time.strftime('%Y%m%d-%H%M%S')}"


def prepare_workdir(config, workdir: Path) -> bool:
    """:func:`train.rundir.prepare_workdir` for this trainer's config and kind."""
    return rundir.prepare_workdir(config, workdir, what=PoseNetTask.what, kind=PoseNetTask.kind)


def train_and_evaluate(config: PoseNetConfig, workdir: str | os.PathLike | None = None, *,
                       log: Callable[[str], None] = lambda s: print(s, file=sys.stderr), stop_after: int | None = None,
                       data: dict[str, Any] | None = None,
                       compiler_options: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """Trains (or resumes) a run of the validated ``config`` in ``workdir`` (default
    ``runs/posenet-<features>-<time>``), then scores it on the test split; ``data``: ``{'train',
    'test'}`` :class:`sand_jax.data.cambridge.PoseSplit` to use instead of the scene ``config``
    names. The rest as :func:`train.finetune.train` (``evaluation`` None when stopped early)."""
    workdir = Path(workdir) if workdir is not None else default_workdir(config)
    rundir.check_workdir(workdir)  # first: a workdir that cannot be written is refused before any work
    branch = load_features(config, finetune.branch_and_head_keys(config.seed)[0])  # ConfigError before writing
    scene = ""
    if data is None:  # DataError before the run directory is written
        data, scene = load_data(config, log), str(scene_folder(config).absolute())
    n = len(data["train"].names)
    if n < config.batch_size:
        raise ConfigError(f"batch-size: the training split has {n} images, fewer than the batch {config.batch_size}")
    task = PoseNetTask(config, data, branch, scene, compiler_options)
    return finetune.train(task, workdir, log=log, stop_after=stop_after, compiler_options=compiler_options)


def evaluate(state: dict, config: PoseNetConfig, group_sizes, l2: bool, test,
             compiler_options: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """Median (and mean) position (m) and rotation (deg) errors of ``state`` on ``test``."""
    inputs = inputs_of(state.get("variables"), test.images, group_sizes, l2, compiler_options)
    x_hat, q_hat = posenet.predict(state["head"], state["reference"], inputs, blocks=config.blocks, width=config.width)
    dx = posenet.position_error(x_hat, test.positions)
    dq = posenet.rotation_error_deg(q_hat, test.quaternions)
    return {"summary": {"median_position_m": float(np.median(dx)), "median_rotation_deg": float(np.median(dq)),
                        "mean_position_m": float(np.mean(dx)), "mean_rotation_deg": float(np.mean(dq)),
                        "test_images": len(dx)}}


def main(argv: list[str] | None = None) -> int:
    return rundir.exit_status(lambda: train_and_evaluate(*parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
