"""Training end to end on tiny crops: real steps, checkpoints, exact resume, refusals, errors.

All runs here share one config of the update step (only bookkeeping differs), so the step is
compiled once for the whole module. The two-device run is in test_train_devices.py.
"""

import json
import shutil
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax.data.record import PairRecord
from train import main as train_main
from train.config import ConfigError, TrainConfig, resolve
from train.trainer import TrainingError, train_and_evaluate

TINY = dict(preset="32D-GL", data="photos", crop_hw=(32, 32), positives=64, min_positives=8, negatives=4, steps=4,
            log_every=1, checkpoint_every=2, eval_points=0, warmup_steps=1)


def tiny_config(**overrides) -> TrainConfig:
    return resolve(TrainConfig(**{**TINY, **overrides}))


def losses_of(run_dir: Path) -> list[float]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["loss"] for line in lines]


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "straight"
    result = train_and_evaluate(tiny_config(), run, log=lambda s: None)
    return run, result


def test_training_writes_logs_config_and_checkpoints(straight_run):
    run, result = straight_run
    assert result["step"] == 4
    logged = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in logged] == [1, 2, 3, 4]
    for m in logged:
        assert np.isfinite(m["loss"]) and m["positive_distance"] >= 0
        assert len(m["negative_distance"]) == 2  # 32D-GL: two groups
        assert m["data_seconds"] >= 0 and "skipped_few_positives" in m
    assert json.loads((run / "config.json").read_text())["preset"] == "32D-GL"
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 4]
    variables, config = sand_jax.checkpoint.load(run)
    assert config["step"] == 4 and config["n_dims"] == 32
    chex.assert_tree_all_finite(variables)
    dense = sand_jax.features(variables, np.zeros((20, 24, 3), np.float32))
    chex.assert_shape(dense, (20, 24, 32))
    chex.assert_type(dense, jnp.float32)


def test_training_changes_the_weights_and_bn_statistics(straight_run):
    run, _ = straight_run
    trained, _ = sand_jax.checkpoint.load(run)
    early, _ = sand_jax.checkpoint.load(run, step=2)
    chex.assert_trees_all_equal_shapes_and_dtypes(trained, early)
    diff = jax.tree.map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
                        trained, early)
    assert max(jax.tree.leaves(diff["params"])) > 0
    assert max(jax.tree.leaves(diff["batch_stats"])) > 0


def test_resume_continues_exactly(straight_run, tmp_path):
    run, _ = straight_run
    resumed = tmp_path / "resumed"
    config = tiny_config()
    first = train_and_evaluate(config, resumed, log=lambda s: None, stop_after=2)
    assert first["step"] == 2
    messages = []
    second = train_and_evaluate(config, resumed, log=messages.append)
    assert second["step"] == 4
    assert any("resumed" in m and "step 2" in m for m in messages)
    chex.assert_trees_all_close(np.asarray(losses_of(resumed)), np.asarray(losses_of(run)), rtol=1e-6)
    a, _ = sand_jax.checkpoint.load(run)
    b, _ = sand_jax.checkpoint.load(resumed)
    chex.assert_trees_all_close(a, b, rtol=1e-5, atol=1e-6)


def test_a_damaged_latest_checkpoint_resumes_from_the_one_before_exactly(straight_run, tmp_path):
    run, _ = straight_run
    damaged = tmp_path / "damaged"
    shutil.copytree(run, damaged)
    for f in (damaged / "checkpoints" / "4" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":  # truncate every data file of step 4
            f.write_bytes(f.read_bytes()[:64])
    messages = []
    result = train_and_evaluate(tiny_config(), damaged, log=messages.append)
    assert result["step"] == 4
    assert any("warning: checkpoint step 4 is damaged" in m for m in messages), messages
    assert any("resumed" in m and "from step 2" in m for m in messages)
    assert (damaged / "corrupt_checkpoints" / "4" / "state").is_dir()  # kept, not deleted
    a, _ = sand_jax.checkpoint.load(run)
    b, _ = sand_jax.checkpoint.load(damaged)
    chex.assert_trees_all_close(a, b, rtol=1e-5, atol=1e-6)
    # Steps 3 and 4 were logged before the damage and again after: one line each.
    logged = [json.loads(line)["step"] for line in (damaged / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4]


def test_a_different_config_is_refused_and_nothing_is_touched(straight_run):
    run, _ = straight_run
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    with pytest.raises(ConfigError, match="different config.*learning_rate"):
        train_and_evaluate(tiny_config(learning_rate=5e-4), run, log=lambda s: None)
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before


def test_a_foreign_non_empty_directory_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        train_and_evaluate(tiny_config(), tmp_path, log=lambda s: None)
    assert (tmp_path / "notes.txt").read_text() == "mine"


class NanSource:
    """Valid pairs whose images contain NaN: the loss becomes NaN at the first step."""

    def __len__(self):
        return 1

    def get(self, seed, index):
        image = np.full((32, 32, 3), np.nan, np.float32)
        matches = np.tile(np.array([[10.0, 10.0, 12.0, 11.0]], np.float32), (64, 1))
        return PairRecord(image, image, matches, np.ones(64, bool), 64)


def test_non_finite_loss_stops_with_the_step_named(tmp_path):
    with pytest.raises(TrainingError, match="non-finite loss.*at step 0.*no checkpoint of .* was saved yet"):
        train_and_evaluate(tiny_config(), tmp_path / "nan", log=lambda s: None,
                           source=NanSource())
    assert not (tmp_path / "nan" / "checkpoints" / "1").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--preset", "64D-X"], "preset"),
        (["--n-dims", "2", "--strategies", "G,I,L"], "more channel groups"),
        (["--strategies", "30:20"], "alpha < beta"),
        (["--steps", "0"], "steps"),
        (["--data", "photos", "--crop-hw", "4000,4000"], "crop"),
        (["--data", "kitti", "--kitti-root", "/nonexistent/kitti"], "/nonexistent/kitti"),
        (["--preset", "32D-GL", "--margins", "0.5"], "margins"),
    ],
)
def test_bad_settings_exit_2_with_one_line_and_write_nothing(argv, message, tmp_path, capsys):
    workdir = tmp_path / "run"
    code = train_main.main([*argv, "--workdir", str(workdir)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert message in err and len(err.splitlines()) == 1, err
    assert not workdir.exists()


def test_every_preset_resolves():
    for name, spec in sand_jax.PRESETS.items():
        config = resolve(TrainConfig(preset=name))
        assert config.n_dims == spec.n_dims
        assert sum(config.group_sizes) == config.n_dims
    assert resolve(TrainConfig(preset="3D-GL")).n_dims == 6
    assert resolve(TrainConfig(preset="32D-GIL")).group_sizes == (11, 11, 10)


def test_the_command_line_trains_on_a_synthetic_kitti_sequence(tmp_path, capsys):
    from sand_jax.data import write_synthetic_kitti

    root = tmp_path / "kitti"
    write_synthetic_kitti(root, n_frames=4)
    flags = []
    for name, value in TINY.items():  # the module's config: the compiled step is reused
        text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        flags += ["--" + name.replace("_", "-"), text]
    workdir = tmp_path / "run"
    code = train_main.main([*flags, "--data", "kitti", "--kitti-root", str(root),
                            "--sequences", "00", "--workdir", str(workdir)])
    assert code == 0, capsys.readouterr().err
    logged = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in logged] == [1, 2, 3, 4]
    assert all(np.isfinite(m["loss"]) for m in logged)
    assert json.loads((workdir / "config.json").read_text())["data"] == "kitti"


def test_cpu_compiler_options_keep_ynnpack_convolutions_for_large_crops():
    from sand_jax.nn.precision import CPU_GRAD_COMPILER_OPTIONS as CPU_TRAIN_COMPILER_OPTIONS
    from train.step import cpu_compiler_options

    # Padded by 50 on each side: 260*260 and 356*612 pixels go to Eigen, 476*1348 does not.
    assert cpu_compiler_options((160, 160)) == CPU_TRAIN_COMPILER_OPTIONS
    assert cpu_compiler_options((256, 512)) == CPU_TRAIN_COMPILER_OPTIONS
    assert cpu_compiler_options((376, 1248)) == {}
    assert cpu_compiler_options((300, 1248), padding=0) == CPU_TRAIN_COMPILER_OPTIONS  # 374k


def test_photos_option_expands_groups_and_refuses_unknown_or_held_out_names():
    from sand_jax.data.photos import GREY_PHOTOS, TRAIN_PHOTOS
    from train.data import build_training_source, training_photos

    assert training_photos(TrainConfig()) == TRAIN_PHOTOS
    both = TrainConfig(photos=("train", "grey", "brick"))
    assert training_photos(both) == TRAIN_PHOTOS + GREY_PHOTOS  # no duplicates
    assert training_photos(TrainConfig(photos=("moon", "astronaut"))) == ("moon", "astronaut")
    with pytest.raises(ConfigError, match=r"^photos: unknown photo 'nope'"):
        build_training_source(resolve(TrainConfig(photos=("nope",))))
    with pytest.raises(ConfigError, match=r"\['coffee'\] are held-out evaluation data"):
        build_training_source(resolve(TrainConfig(photos=("moon", "coffee"))))


def test_closing_evaluation_scores_the_trained_and_the_initial_network(tmp_path, monkeypatch):
    import train.heldout
    import train.step

    seen = []

    def fake_evaluate(variables, config, *, log=print):  # records which network was scored
        kernel = np.asarray(variables["params"]["final"]["kernel"])
        seen.append(kernel)
        return {"middlebury": {"kernel_sum": float(kernel.sum())}}

    monkeypatch.setattr(train.heldout, "evaluate_heldout", fake_evaluate)
    config = tiny_config(eval_points=8, eval_every=0)  # the closing evaluation only
    run = tmp_path / "run"
    result = train_and_evaluate(config, run, log=lambda s: None)
    assert json.loads((run / "evaluation.json").read_text()) == result["evaluation"]
    assert set(result["evaluation"]) == {"middlebury", "initial"}
    trained, _ = sand_jax.checkpoint.load(run)
    chex.assert_trees_all_equal(seen[0], trained["params"]["final"]["kernel"])
    # The run's own step-0 network: the init key is the first half of the split seed key.
    init = train.step.initial_state(config, jax.random.split(jax.random.key(config.seed))[0])
    chex.assert_trees_all_equal(seen[1], init["variables"]["params"]["final"]["kernel"])
    assert not np.allclose(seen[0], seen[1])
