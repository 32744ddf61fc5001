"""Error paths with no other test: checkpoint loading and saving, every ``validate`` branch of the
training config, too many devices, and bad flags on the command line.

Each refusal must raise the documented exception type with a message naming the offending
path, step or setting, and must leave whatever the user already saved byte-for-byte intact.
The checkpoints here hold a tiny pytree with the keys ``save``/``load`` need, not a network:
nothing is compiled.
"""

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from sand_jax import checkpoint
from sand_jax.checkpoint import CheckpointError
from train import main as train_main
from train.config import ConfigError, TrainConfig, resolve, validate

ROOT = Path(__file__).resolve().parents[1]
N_DIMS = 4


def tiny_variables(seed: int = 0) -> dict:
    """A small pytree shaped like SAND variables where it matters: params/final/kernel
    (whose last axis is n_dims) and a batch_stats collection."""
    rng = np.random.default_rng(seed)
    return {
        "params": {
            "conv": {"kernel": rng.standard_normal((3, 3, 3, 8)).astype(np.float32)},
            "final": {"kernel": rng.standard_normal((1, 1, 8, N_DIMS)).astype(np.float32)},
        },
        "batch_stats": {"bn": {"mean": rng.standard_normal(8).astype(np.float32),
                               "var": rng.uniform(0.5, 1.5, 8).astype(np.float32)}},
    }


def snapshot(path: Path) -> dict[str, bytes] | None:
    """Every file under ``path`` (relative path -> bytes), plus empty folders; None if absent."""
    if not path.exists():
        return None
    if path.is_file():
        return {".": path.read_bytes()}
    out = {}
    for root, dirs, files in os.walk(path):
        rel = Path(root).relative_to(path)
        if not dirs and not files:
            out[f"{rel}/"] = b""
        for name in files:
            out[str(rel / name)] = (Path(root) / name).read_bytes()
    return out


def assert_same_tree(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)
    assert jax.tree.structure(a) == jax.tree.structure(b)


def write_raw(run: Path, state, config, step: int = 1, *, checksums: bool = False) -> None:
    """A checkpoint written straight through Orbax (as a foreign writer would; ``checksums``:
    with the state's digests, as this sand-jax writes them)."""
    mngr = checkpoint.manager(run, keep=None)
    items = dict(state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(config))
    if checksums:
        items["checksums"] = ocp.args.JsonSave(checkpoint.tree_checksums(state))
    mngr.save(step, args=ocp.args.Composite(**items))
    mngr.wait_until_finished()
    mngr.close()


@pytest.fixture(scope="module")
def run_3_5(tmp_path_factory):
    """A run directory with complete checkpoints at steps 3 and 5 (read-only for the tests)."""
    run = tmp_path_factory.mktemp("runs") / "run"
    checkpoint.save(run, tiny_variables(3), {"lr": 3}, step=3)
    checkpoint.save(run, tiny_variables(5), {"lr": 5}, step=5)
    return run


# --------------------------------------------------------------------------------------------
# checkpoint.load


def test_load_of_a_step_that_was_not_saved_names_it_and_the_saved_steps(run_3_5):
    before = snapshot(run_3_5)
    for path in (run_3_5, run_3_5 / "checkpoints"):
        with pytest.raises(CheckpointError, match=re.escape(
                f"{run_3_5}: no checkpoint for step 4; saved steps: [3, 5]")):
            checkpoint.load(path, step=4)
    assert snapshot(run_3_5) == before
    # the run itself is still readable, at its latest and at an earlier step
    variables, config = checkpoint.load(run_3_5)
    assert config["step"] == 5 and config["lr"] == 5
    assert_same_tree(variables, tiny_variables(5))
    variables, config = checkpoint.load(run_3_5, step=3)
    assert config["step"] == 3 and config["lr"] == 3
    assert_same_tree(variables, tiny_variables(3))


def test_load_of_a_step_folder_with_another_step_requested(run_3_5):
    folder = run_3_5 / "checkpoints" / "3"
    with pytest.raises(CheckpointError, match=re.escape(
            f"{folder} is step 3, not the requested step 5")):
        checkpoint.load(folder, step=5)
    assert checkpoint.load(folder, step=3)[1]["step"] == 3


def _missing(tmp_path):
    return tmp_path / "nowhere", "no such run directory or checkpoint"


def _empty_dir(tmp_path):
    (tmp_path / "empty").mkdir()
    return tmp_path / "empty", "not a run directory (no checkpoints/ folder)"


def _a_file(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    return tmp_path / "notes.txt", "not a run directory (no checkpoints/ folder)"


def _empty_checkpoints(tmp_path):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    return tmp_path / "run", "the run has no complete checkpoint yet"


def _only_an_interrupted_save(tmp_path):
    # Orbax writes <step>.orbax-checkpoint-tmp-<timestamp>/ and renames it when complete:
    # a run killed mid-save leaves only that folder.
    run = tmp_path / "run"
    checkpoint.save(run, tiny_variables(), {}, step=3)
    os.rename(run / "checkpoints" / "3", run / "checkpoints" / "3.orbax-checkpoint-tmp-1010101")
    return run, "the run has no complete checkpoint yet"


@pytest.mark.parametrize("make", [_missing, _empty_dir, _a_file, _empty_checkpoints,
                                  _only_an_interrupted_save])
def test_load_without_a_complete_checkpoint_names_the_path(make, tmp_path):
    path, message = make(tmp_path)
    before = snapshot(tmp_path)
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: {message}")):
        checkpoint.load(path)
    assert snapshot(tmp_path) == before  # nothing created, removed or cleaned up


def test_an_interrupted_save_is_skipped_for_the_last_complete_step(tmp_path):
    run = tmp_path / "run"
    checkpoint.save(run, tiny_variables(2), {}, step=2)
    checkpoint.save(run, tiny_variables(4), {}, step=4)
    os.rename(run / "checkpoints" / "4", run / "checkpoints" / "4.orbax-checkpoint-tmp-1010101")
    before = snapshot(run)
    variables, config = checkpoint.load(run)
    assert config["step"] == 2
    assert_same_tree(variables, tiny_variables(2))
    with pytest.raises(CheckpointError, match=re.escape(
            f"{run}: no checkpoint for step 4; saved steps: [2]")):
        checkpoint.load(run, step=4)
    assert snapshot(run) == before


@pytest.mark.parametrize("item, message", [("config", "step 3: cannot read its config"),
                                           ("state", "step 3: cannot restore its variables")])
def test_load_of_a_damaged_step_names_the_step(item, message, tmp_path):
    run = tmp_path / "run"
    checkpoint.save(run, tiny_variables(), {}, step=3)
    shutil.rmtree(run / "checkpoints" / "3" / item)
    with pytest.raises(CheckpointError, match=re.escape(f"{run}: {message} (") + f".*{item}"):
        checkpoint.load(run)


def test_load_refuses_another_format_version(tmp_path, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setattr(checkpoint, "FORMAT_VERSION", 999)
    checkpoint.save(run, tiny_variables(), {}, step=1)
    monkeypatch.undo()
    with pytest.raises(CheckpointError, match=re.escape(
            f"{run}: checkpoint format version 999, this sand-jax reads version "
            f"{checkpoint.FORMAT_VERSION}")):
        checkpoint.load(run)


@pytest.mark.parametrize(
    "state, message",
    [
        ({"step": np.int32(7)}, "step 1 holds no 'variables'"),
        ({"variables": {"params": tiny_variables()["params"]}},
         "the variables of step 1 have no 'batch_stats'"),
        ({"variables": {"batch_stats": tiny_variables()["batch_stats"]}},
         "the variables of step 1 have no 'params'"),
    ],
)
def test_load_of_a_checkpoint_without_network_variables_names_what_is_missing(
        state, message, tmp_path):
    run = tmp_path / "run"
    write_raw(run, state, {"format_version": checkpoint.FORMAT_VERSION, "kind": "sand", "checksummed": True},
              checksums=True)
    with pytest.raises(CheckpointError, match=re.escape(f"{run}: {message}")):
        checkpoint.load(run)


# --------------------------------------------------------------------------------------------
# checkpoint.save


def test_save_refuses_to_overwrite_a_step_and_leaves_it_unchanged(tmp_path):
    run = tmp_path / "run"
    mine = tiny_variables(1)
    checkpoint.save(run, mine, {"lr": 1}, step=3)
    before = snapshot(run)
    with pytest.raises(CheckpointError, match=re.escape(
            f"{run}: step 3 already exists; refusing to overwrite it")):
        checkpoint.save(run, tiny_variables(2), {"lr": 2}, step=3)
    assert snapshot(run) == before
    variables, config = checkpoint.load(run, step=3)
    assert config["lr"] == 1
    assert_same_tree(variables, mine)


def test_save_keeps_every_earlier_step(tmp_path):
    # Training keeps the latest keep_checkpoints (default 3); an explicit save prunes nothing.
    run = tmp_path / "run"
    for step in range(1, 5):
        checkpoint.save(run, tiny_variables(step), {}, step=step)
    for step in range(1, 5):
        variables, config = checkpoint.load(run, step=step)
        assert config["step"] == step
        assert_same_tree(variables, tiny_variables(step))


@pytest.mark.parametrize("variables", [{"params": {"conv": {"kernel": np.zeros((1, 1, 3, 8))}}},
                                       {"weights": np.zeros(3)}])
def test_save_of_non_network_variables_is_refused_before_anything_is_written(variables, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(CheckpointError, match=re.escape("params['final']['kernel']")):
        checkpoint.save(run, variables, {}, step=1)
    assert not run.exists()


# --------------------------------------------------------------------------------------------
# train.config.validate: every branch not reached by test_train's command-line cases

BASE = resolve(TrainConfig())  # the default (32D-GL on rendered scenes): valid


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(n_dims=-1), "n_dims"),
        (dict(strategies=(), margins=()), "strategies"),
        (dict(margins=(0.5, 0.0)), "margins"),
        (dict(margins=(0.5, -0.3)), "margins"),
        (dict(data="imagenet"), "data"),
        (dict(data="kitti", kitti_root=""), "kitti_root"),
        (dict(data="kitti", kitti_root="/data/kitti", sequences=()), "sequences"),
        (dict(data="disparity"), "data_root"),
        (dict(data="flow"), "data_root"),
        (dict(data="depth"), "data_root"),
        (dict(crop_hw=(15, 160)), "crop_hw"),
        (dict(crop_hw=(160,)), "crop_hw"),
        (dict(crop_hw=(160, 160, 3)), "crop_hw"),
        (dict(positives=0), "positives"),
        (dict(min_positives=-1), "min_positives"),
        (dict(positives=64, min_positives=65), "min_positives"),
        (dict(negatives=0), "negatives"),
        (dict(augment=-0.1), "augment"),
        (dict(descriptor_init_scale=0.0), "descriptor_init_scale"),
        (dict(batch_size=0), "batch_size"),
        (dict(devices=-1), "devices"),
        (dict(batch_size=4, devices=3), "devices"),
        (dict(learning_rate=0.0), "learning_rate"),
        (dict(learning_rate=-3e-4), "learning_rate"),
        (dict(learning_rate=float("nan")), "learning_rate"),
        (dict(learning_rate=float("inf")), "learning_rate"),
        (dict(augment=float("inf")), "augment"),
        (dict(warmup_steps=-1), "warmup_steps"),
        (dict(schedule="linear"), "schedule"),
        (dict(final_lr_fraction=-0.1), "final_lr_fraction"),
        (dict(final_lr_fraction=1.5), "final_lr_fraction"),
        (dict(grad_clip=-1.0), "grad_clip"),
        (dict(weight_decay=-1e-4), "weight_decay"),
        (dict(bn_momentum=1.0), "bn_momentum"),
        (dict(bn_momentum=-0.1), "bn_momentum"),
        (dict(log_every=0), "log_every"),
        (dict(checkpoint_every=0), "checkpoint_every"),
        (dict(keep_checkpoints=0), "keep_checkpoints"),
        (dict(eval_points=-1), "eval_points"),
        (dict(precision="fp16"), "precision"),
        (dict(data_workers=-1), "data_workers"),
        (dict(distributed=True, coordinator_address="h:1", num_processes=2), "coordinator_address"),
        (dict(coordinator_address="h:1", num_processes=2, process_id=0), "distributed"),
        (dict(distributed=True, coordinator_address="h", num_processes=2, process_id=0), "coordinator_address"),
        (dict(distributed=True, coordinator_address="h:1", num_processes=2, process_id=2), "process_id"),
    ],
    ids=lambda v: ",".join(f"{k}={v[k]!r}" for k in v) if isinstance(v, dict) else None,
)
def test_validate_names_the_bad_setting_and_its_value(overrides, field):
    config = dataclasses.replace(BASE, **overrides)
    flag = field.replace("_", "-")
    got = re.escape(f"(got {getattr(config, field)!r})")
    with pytest.raises(ConfigError, match=rf"^{re.escape(flag)}: .+ {got}$"):
        validate(config)


def test_validate_accepts_the_edges_of_each_range():
    # The bounds the table above steps over are themselves valid.
    validate(dataclasses.replace(
        BASE, crop_hw=(16, 16), positives=1, min_positives=1, negatives=1, augment=0.0,
        batch_size=3, devices=3, warmup_steps=0, schedule="constant", final_lr_fraction=1.0,
        grad_clip=0.0, weight_decay=0.0, bn_momentum=0.0, log_every=1, checkpoint_every=1,
        keep_checkpoints=1, eval_points=0,
    ))
    validate(dataclasses.replace(BASE, min_positives=0, final_lr_fraction=0.0, devices=0))


# --------------------------------------------------------------------------------------------
# --devices beyond the local devices (checked by train.trainer.choose_devices)


def test_more_devices_than_available_is_a_config_error():
    from train.trainer import choose_devices

    n = jax.device_count()
    config = dataclasses.replace(BASE, devices=n + 1, batch_size=n + 1)
    validate(config)  # divides the batch: only the device count can refuse it
    with pytest.raises(ConfigError, match=rf"^devices: {n + 1} requested, {n} available$"):
        choose_devices(config)
    assert choose_devices(dataclasses.replace(BASE, devices=n, batch_size=n)) == n


def _too_many_devices(workdir: Path) -> list[str]:
    n = jax.device_count() + 1
    return ["--devices", str(n), "--batch-size", str(n), "--workdir", str(workdir)]


def test_the_command_line_with_too_many_devices_exits_2(tmp_path, capsys):
    code = train_main.main(_too_many_devices(tmp_path / "run"))
    err = capsys.readouterr().err.strip()
    assert code == 2
    n = jax.device_count()
    assert err == f"error: devices: {n + 1} requested, {n} available", err


def test_the_command_line_with_too_many_devices_writes_nothing(tmp_path, capsys):
    workdir = tmp_path / "run"
    assert train_main.main(_too_many_devices(workdir)) == 2
    assert not workdir.exists(), sorted(os.listdir(workdir))


# --------------------------------------------------------------------------------------------
# python -m train.main with a bad flag value: exit 2, an existing workdir untouched


def _workdir_with_my_files(tmp_path: Path) -> Path:
    workdir = tmp_path / "mine"
    workdir.mkdir()
    (workdir / "notes.txt").write_text("mine")
    return workdir


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--steps", "abc"], "argument --steps: invalid int value: 'abc'"),
        (["--crop-hw", "160,x"], "argument --crop-hw: invalid"),
        (["--l2-normalize", "maybe"], "argument --l2-normalize: expected true/false, got 'maybe'"),
        (["--learning-rate", "fast"], "argument --learning-rate: invalid float value: 'fast'"),
        (["--no-such-flag", "1"], "unrecognized arguments: --no-such-flag"),
    ],
)
def test_an_unparsable_flag_exits_2_and_leaves_the_workdir_alone(argv, message, tmp_path, capsys):
    workdir = _workdir_with_my_files(tmp_path)
    before = snapshot(workdir)
    with pytest.raises(SystemExit) as info:
        train_main.main([*argv, "--workdir", str(workdir)])
    assert info.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]
    assert snapshot(workdir) == before


def test_python_m_train_main_with_a_bad_value_exits_2_and_leaves_the_workdir_alone(tmp_path):
    workdir = _workdir_with_my_files(tmp_path)
    before = snapshot(workdir)
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-m", "train.main", "--learning-rate", "0", "--workdir", str(workdir)],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1] == \
        "error: learning-rate: must be finite and positive (got 0.0)"
    assert proc.stdout == ""
    assert snapshot(workdir) == before
