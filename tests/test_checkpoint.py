"""sand_jax.checkpoint: write_step refuses non-finite state for every trainer (naming the leaf,
nothing written), every checkpoint's config names its run's kind and carries the checksummed mark (a config
without either is refused), and the one reader checks the kind when asked."""

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

import sand_jax
from sand_jax import checkpoint
from train import rundir


def _state(var=1.0):
    return {"step": np.int32(3), "head": {"bn": {"mean": np.zeros(2, np.float32), "var": np.array([1.0, var], np.float32)}},
            "reference": {"position": np.zeros(3, np.float32)}}


def test_write_step_refuses_non_finite_state_and_writes_nothing(tmp_path):
    mngr = checkpoint.manager(tmp_path / "run")
    try:
        for bad in (np.inf, np.nan):
            with pytest.raises(checkpoint.NonFiniteStateError,
                               match=r"non-finite values \(NaN or inf\) in head/bn/var at step 3; refusing") as e:
                checkpoint.write_step(mngr, 3, _state(bad), checkpoint.checkpoint_config({}, None, kind="posenet"))
            # The fields a caller words its own message from (the fine-tuning loop), never parsed.
            assert (e.value.leaf, e.value.step) == ("head/bn/var", 3)
            assert e.value.problem == "non-finite values (NaN or inf) in head/bn/var at step 3"
        assert mngr.all_steps() == [] and not list((tmp_path / "run" / "checkpoints").iterdir())
        assert issubclass(checkpoint.NonFiniteStateError, checkpoint.CheckpointError)
        checkpoint.write_step(mngr, 3, _state(), checkpoint.checkpoint_config({}, None, kind="posenet"))
        assert mngr.all_steps() == [3]
    finally:
        mngr.close()
    state, config = checkpoint.load_state(tmp_path / "run", kind="posenet", keys=("variables", "head", "reference"))
    assert set(state) == {"head", "reference"}  # a run without a SAND branch has no 'variables'
    np.testing.assert_array_equal(np.asarray(state["head"]["bn"]["var"]), [1.0, 1.0])
    assert config["kind"] == "posenet" and config["n_dims"] == 0 and config["step"] == 3


def test_first_non_finite_names_the_leaf():
    state = _state(np.inf)
    assert checkpoint.first_non_finite(state) == "head/bn/var"
    assert checkpoint.first_non_finite(_state()) is None
    assert checkpoint.first_non_finite({"a": [np.ones(1), np.array([np.nan])]}) == "a/1"


def test_every_run_names_its_kind_and_the_reader_checks_it(tmp_path):
    abstract = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), 2))
    variables = jax.tree.map(lambda a: np.ones(a.shape, a.dtype), abstract)
    checkpoint.save(tmp_path / "sand", variables, {"seed": 0}, 1)  # as train.main's checkpoints: kind 'sand'
    _, config = checkpoint.load(tmp_path / "sand", kind="sand")
    assert config["kind"] == "sand"
    with pytest.raises(checkpoint.CheckpointError, match="a SAND network run \\(kind 'sand'\\), not a disparity or segmentation head run \\(kind 'disparity'\\)"):
        checkpoint.load(tmp_path / "sand", kind="disparity")
    checkpoint.save(tmp_path / "head", variables, {"kind": "disparity", "task": "disparity"}, 1)
    assert checkpoint.load(tmp_path / "head", kind="disparity")[1]["kind"] == "disparity"
    with pytest.raises(checkpoint.CheckpointError, match="a disparity or segmentation head run \\(kind 'disparity'\\), not a PoseNet run"):
        checkpoint.load_state(tmp_path / "head", kind="posenet", keys=("head",))
    # A config without a kind is refused, whatever else it names.
    with pytest.raises(checkpoint.CheckpointError, match="names no run kind"):
        checkpoint.run_kind({"task": "disparity", "width": 16})
    with pytest.raises(checkpoint.CheckpointError, match="head: the config names no run kind"):
        checkpoint.check_kind({"preset": "32D-GL"}, "sand", "head")
    with pytest.raises(checkpoint.CheckpointError, match="unknown run kind"):
        checkpoint.run_kind({"kind": "other"})
    assert tuple(rundir.KIND_PROGRAMS) == checkpoint.RUN_KINDS == tuple(checkpoint.KIND_NAMES)


def test_every_trainer_exits_3_on_refused_non_finite_state(capsys):
    """train.main's trainer lets write_step's error through: its command ends in one line, exit 3."""

    def run():
        raise checkpoint.NonFiniteStateError("variables/params/x", 5)

    assert rundir.exit_status(run) == 3
    err = capsys.readouterr().err
    assert err == "error: non-finite values (NaN or inf) in variables/params/x at step 5; refusing to save the state\n"


@pytest.mark.parametrize("drop, reason", [("kind", "names no run kind"), ("checksummed", "no checksummed mark")])
def test_a_config_without_its_kind_or_checksummed_mark_is_refused(drop, reason, tmp_path):
    """Written by Orbax directly with everything else intact: the state and its digests are
    there, only the config lacks the mark every checkpoint this sand-jax writes carries."""
    state = _state()
    config = checkpoint.checkpoint_config({}, None, kind="posenet")
    del config[drop]
    mngr = checkpoint.manager(tmp_path / "run", keep=None)
    try:
        mngr.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             config=ocp.args.JsonSave(config),
                                             checksums=ocp.args.JsonSave(checkpoint.tree_checksums(state))))
        mngr.wait_until_finished()
    finally:
        mngr.close()
    with pytest.raises(checkpoint.CheckpointError, match=reason):
        checkpoint.load_state(tmp_path / "run", keys=("head",))
