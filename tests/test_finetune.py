"""train.finetune, the loop every head trains in, tested once on a toy task (a linear head on raw
images: compiles in a moment): logging and metrics, checkpoints stamped with the task's kind,
exact resume after a kill (metrics trimmed, no duplicate line: issue 29 D3), the fall-back past a
damaged latest checkpoint (D4), the non-finite loss and state guards (exit 3), the evaluation
hook; the workdir refusals of both trainers' commands (W1: under a file or /proc, one line, exit
2) and a trainer never adopting another trainer's run (X1)."""

import dataclasses
import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import checkpoint
from train import finetune, rundir
from train.config import ConfigError
from train.config_base import SectionedConfig, field
from train.rundir import METRICS_FILE, TrainingError


@dataclasses.dataclass(frozen=True)
class ToyConfig(SectionedConfig):
    steps: int = field("optim", 4)
    learning_rate: float = field("optim", 0.1)
    feature_lr_scale: float = field("optim", 0.0)
    batch_size: int = field("optim", 2)
    nan_at: int = field("data", -1)  # the images of this step are NaN (a non-finite loss)
    blow_up_at: int = field("data", -1)  # the head's statistic overflows at this step (the loss stays finite)
    seed: int = field("run", 0)
    log_every: int = field("run", 1)
    checkpoint_every: int = field("run", 2)
    keep_checkpoints: int = field("run", 3)


@dataclasses.dataclass(frozen=True)
class ToyHead(finetune.ConfigHead):
    """``pred = mean_pixels(inputs) @ w``, squared error; ``var`` a batch statistic the loss
    never reads (as a batch norm's running variance under ``x / sqrt(inf) = 0``)."""

    config: ToyConfig

    @property
    def finetunes(self) -> bool:
        return False

    def init(self, key, n_channels):
        return {"params": {"w": jnp.zeros((n_channels,))}, "batch_stats": {"var": jnp.ones(())}}

    def images(self, batch):
        return batch["images"]

    def loss(self, params, batch_stats, inputs, batch, state):
        loss = jnp.mean((inputs.mean((1, 2)) @ params["w"] - batch["target"]) ** 2)
        return loss, ({"mse": loss}, {"var": batch_stats["var"] * batch["scale"]})


class ToyTask(finetune.Task):
    kind = "posenet"  # any fine-tuning kind: the loop reads none of the task's meaning
    what = "a toy config"
    shown = ("loss", "mse")

    def __init__(self, config: ToyConfig) -> None:
        super().__init__(config, ToyHead(dataclasses.replace(config, nan_at=-1, blow_up_at=-1)),
                         None, finetune_from=config.steps,
                         stored={"toy": True})
        self.calls = []

    def batch(self, step, phase):
        rng = np.random.default_rng([self.config.seed, step])
        images = rng.uniform(size=(2, 4, 4, 3)).astype(np.float32)
        if step == self.config.nan_at:
            images[:] = np.nan
        scale = np.float32(np.inf if step == self.config.blow_up_at else 1.0)
        skipped = int(step == 1)
        return ({"images": images, "target": rng.uniform(size=2).astype(np.float32), "scale": scale},
                {"skipped_corrupt": skipped, "errors": ["record 7: a broken file"] * skipped})

    def prepare(self, start):
        self.calls.append(("prepare", start))

    def at_last_step(self, state, phase):
        self.calls.append(("last", phase))
        return state

    def evaluate(self, state, seconds):
        return {"summary": {"w": [float(x) for x in state["head"]["params"]["w"]]}, "seconds": seconds}


def _train(config, workdir, **kwargs):
    lines = []
    task = ToyTask(config)
    result = finetune.train(task, workdir, log=lines.append, **kwargs)
    return result, lines, task


def _steps(workdir):
    return [json.loads(x)["step"] for x in (workdir / METRICS_FILE).read_text().splitlines()]


def _saved(workdir):
    return sorted(int(p.name) for p in (workdir / checkpoint.CHECKPOINT_SUBDIR).glob("[0-9]*"))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("toy") / "full"
    return (workdir, *_train(ToyConfig(), workdir))


def _head(workdir):
    state, config = checkpoint.load_state(workdir, kind="posenet", keys=("head",))
    return config, np.asarray(state["head"]["params"]["w"])


def test_a_run_logs_checkpoints_and_evaluates(full_run):
    workdir, result, lines, task = full_run
    assert result["step"] == 4 and np.isfinite(result["metrics"]["loss"])
    logged = [json.loads(x) for x in (workdir / METRICS_FILE).read_text().splitlines()]
    assert [x["step"] for x in logged] == [1, 2, 3, 4]
    assert all(x["phase"] == "frozen" and x["steps_per_second"] > 0 and x["grad_norm"] > 0 for x in logged)
    assert [x["skipped_corrupt"] for x in logged] == [0, 1, 1, 1]  # totals since the start
    assert any("skipped a record: record 7: a broken file" in s for s in lines)
    assert any(s.startswith("[#####") and "4/4 frozen loss" in s for s in lines)  # the progress line
    assert _saved(workdir) == [2, 4]
    config, w = _head(workdir)
    assert config["kind"] == "posenet" and config["toy"] is True and config["n_dims"] == 0 and config["step"] == 4
    assert json.loads((workdir / rundir.CONFIG_FILE).read_text())["kind"] == "posenet"
    assert task.calls == [("prepare", 0), ("last", "frozen")]
    evaluation = json.loads((workdir / "evaluation.json").read_text())
    np.testing.assert_array_equal(evaluation["summary"]["w"], w)
    assert evaluation["seconds"]["training"] > 0 and result["evaluation"] == evaluation


def test_resume_after_a_kill_is_exact_and_logs_each_step_once(full_run, tmp_path):
    """Killed after logging step 3 and before saving it, in the middle of a line: the resumed
    run restores step 2, drops the later lines, and ends where the uninterrupted run did."""
    workdir = tmp_path / "cut"
    _train(ToyConfig(), workdir, stop_after=3)
    assert _saved(workdir) == [2, 3] and _steps(workdir) == [1, 2, 3]
    shutil.rmtree(workdir / checkpoint.CHECKPOINT_SUBDIR / "3")
    with (workdir / METRICS_FILE).open("a") as f:
        f.write('{"step": 4, "lo')
    result, lines, task = _train(ToyConfig(), workdir)
    assert f"resumed {workdir} from step 2" in lines and task.calls[0] == ("prepare", 2)
    assert result["step"] == 4 and _steps(workdir) == [1, 2, 3, 4]
    np.testing.assert_array_equal(_head(workdir)[1], _head(full_run[0])[1])


def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_intact_one(full_run, tmp_path):
    workdir = tmp_path / "damaged"
    _train(ToyConfig(), workdir, stop_after=3)
    shutil.rmtree(workdir / checkpoint.CHECKPOINT_SUBDIR / "3" / "state")
    result, lines, _ = _train(ToyConfig(), workdir)
    assert any("checkpoint step 3 is damaged" in s and "corrupt_checkpoints" in s for s in lines)
    assert (workdir / "corrupt_checkpoints" / "3").is_dir()  # moved, never deleted
    assert f"resumed {workdir} from step 2" in lines and result["step"] == 4
    assert _steps(workdir) == [1, 2, 3, 4]
    np.testing.assert_array_equal(_head(workdir)[1], _head(full_run[0])[1])


def test_a_non_finite_loss_stops_without_saving_its_step(tmp_path):
    workdir = tmp_path / "nan"
    with pytest.raises(TrainingError, match=r"non-finite loss \(nan\) at step 2; stopped without saving it. "
                                            r"The last good checkpoint is step 2"):
        _train(ToyConfig(nan_at=2), workdir)
    assert _saved(workdir) == [2] and _steps(workdir) == [1, 2]


def test_non_finite_state_is_never_saved_and_exits_3(tmp_path, capsys):
    workdir = tmp_path / "inf"
    # Step 1 overflows the statistic under a finite loss; the checkpoint of step 2 refuses it.
    code = rundir.exit_status(lambda: _train(ToyConfig(blow_up_at=1), workdir))
    err = capsys.readouterr().err
    assert code == 3 and len(err.strip().splitlines()) == 1
    assert "non-finite values (NaN or inf) in head/batch_stats/var at step 2; stopped without saving it" in err
    assert _saved(workdir) == [] and _steps(workdir) == [1, 2]  # the losses were finite


def test_the_workdir_is_refused_in_one_line_before_any_write(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for workdir, match in [(blocker / "run", "is a file"), (blocker, "not a directory")]:
        with pytest.raises(ConfigError, match=match):
            _train(ToyConfig(), workdir)
    with pytest.raises(ConfigError, match="workdir: cannot (create|write)"):
        _train(ToyConfig(), tmp_path.joinpath("/proc/sand-jax-no-such/run"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_a_trainer_never_adopts_another_trainers_run(tmp_path):
    """X1: the run of another trainer (its config.json names its kind) or a config.json without
    a kind, even of this trainer's own fields, is refused and left as it was."""
    from train.disparity_config import DisparityConfig

    other = tmp_path / "disparity-run"
    assert rundir.prepare_workdir(DisparityConfig(), other, kind="disparity") is False
    before = (other / rundir.CONFIG_FILE).read_text()
    with pytest.raises(ConfigError, match="holds a train.disparity run, not a train.posenet run"):
        _train(ToyConfig(), other)
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / rundir.CONFIG_FILE).write_text(json.dumps(DisparityConfig().to_json()))
    with pytest.raises(ConfigError, match="names no run kind"):
        _train(ToyConfig(), legacy)
    assert (other / rundir.CONFIG_FILE).read_text() == before and _saved_none(other, legacy)
    # train.main's runs are of kind 'sand' (its trainer passes none), refused here too.
    from train.config import TrainConfig, resolve

    sand = tmp_path / "sand-run"
    assert rundir.prepare_workdir(resolve(TrainConfig()), sand) is False
    assert json.loads((sand / rundir.CONFIG_FILE).read_text())["kind"] == "sand"
    assert rundir.prepare_workdir(resolve(TrainConfig()), sand) is True
    with pytest.raises(ConfigError, match="holds a train.main run, not a train.posenet run"):
        _train(ToyConfig(), sand)
    own = tmp_path / "own"
    own.mkdir()
    (own / rundir.CONFIG_FILE).write_text(json.dumps(ToyConfig().to_json()))
    with pytest.raises(ConfigError, match="names no run kind"):
        rundir.prepare_workdir(ToyConfig(), own, kind="posenet")


def _saved_none(*workdirs):
    return all(not (w / checkpoint.CHECKPOINT_SUBDIR).exists() for w in workdirs)


@pytest.fixture(scope="module")
def tiny_sand(tmp_path_factory):
    from tiny_runs import save_tiny_sand_run

    return save_tiny_sand_run(tmp_path_factory.mktemp("sand") / "run")


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from sand_jax.data import cambridge
    from test_posenet import synthetic_splits

    root = tmp_path_factory.mktemp("scene")
    cambridge.write_scene(root, synthetic_splits(n_train=2, n_test=1, hw=(16, 16)))
    return root


@pytest.mark.parametrize("trainer", ["disparity", "posenet"])
@pytest.mark.parametrize("where", ["file", "proc"])
def test_both_trainers_refuse_an_unwritable_workdir_in_one_line(trainer, where, tmp_path, capsys, tiny_sand, tiny_scene):
    """W1: ``--workdir`` under a file, or under /proc (which even root cannot write)."""
    from train import disparity, posenet

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    workdir = blocker / "run" if where == "file" else "/proc/sand-jax-no-such/run"
    if trainer == "disparity":
        code = disparity.main(["--features", str(tiny_sand), "--crop-hw", "32,64", "--max-disparity", "16",
                               "--width", "2", "--steps", "1", "--finetune-after", "1", "--workdir", str(workdir)])
    else:
        code = posenet.main(["--features", "none", "--data-root", str(tiny_scene), "--image-hw", "16,16",
                             "--blocks", "1", "--width", "4", "--batch-size", "2", "--workdir", str(workdir)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: workdir: ") and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
