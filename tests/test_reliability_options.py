"""Issue 36, classes 5 and 6: train.main's options bounded by their meaning (C4, C8), a step
that cannot fit in memory refused before anything is allocated (L1, L2), and paths stored in a
run stored absolute (I1). Nothing here compiles or trains: every refusal is at parse time,
and the init:RUN cases read tiny saved checkpoints."""

import numpy as np
import pytest

from sand_jax import checkpoint, models
from train import config as config_lib
from train import main as train_main

import tiny_runs  # tests/ is on sys.path under pytest

GIB = 2**30


def parse(*argv):
    return config_lib.parse_command(list(argv))[0]


@pytest.fixture
def machine_of(monkeypatch):
    """Sets the physical memory train.config sees (the estimate's bound), in GiB."""

    def set_memory(gib):
        monkeypatch.setattr(config_lib, "machine_memory_bytes", lambda: int(gib * GIB))

    return set_memory


@pytest.mark.parametrize("argv, message", [
    # L1: cannot allocate 74.5 GiB, a traceback after 4 s.
    (["--crop-hw", "100000,100000"], "a step of 1 pair(s) of 100000x100000 px needs about"),
    # L2: wrote a run and rendered for about 11 hours before its first step.
    (["--batch-size", "100000"], "a step of 100000 pair(s) of 160x160 px needs about"),
])
def test_a_step_that_cannot_fit_in_memory_is_refused_before_the_run_is_written(argv, message, machine_of,
                                                                                tmp_path, capsys):
    machine_of(64)
    workdir = tmp_path / "run"
    code = train_main.main([*argv, "--workdir", str(workdir)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: crop-hw, batch-size: ") and message in err, err
    assert "more than this machine's 64.0 GiB" in err and len(err.strip().splitlines()) == 1
    assert not workdir.exists()


def test_the_memory_estimate_is_its_stated_formula_and_its_bound_is_the_machine(machine_of):
    """step_memory_bytes against a transcription of the help's rule: fixed + pairs x (padded
    pixels x (6 KiB + 32 B per channel) + 512 B per (positive, candidate, group) + 24 B per
    whole-image (positive, candidate, group)); the bound is the machine's memory."""
    c = parse("--crop-hw", "64,96", "--batch-size", "3", "--positives", "100", "--negatives", "10",
              "--n-dims", "16", "--strategies", "G,0:8", "--margins", "0.5,0.5",
              "--whole-image-weight", "1", "--whole-image-stride", "8")
    padded = (64 + 100) * (96 + 100)
    candidates = 8 * 12  # rows 0, 8, ..., 56 and columns 0, 8, ..., 88
    per_pair = padded * (6144 + 32 * 16) + 512 * 100 * 10 * 2 + 24 * 100 * candidates * 2
    assert config_lib.step_memory_bytes(c) == 256 * 2**20 + 3 * per_pair
    default = config_lib.step_memory_bytes(parse())
    machine_of(default / GIB + 0.01)
    parse()  # fits
    machine_of(default / GIB - 0.01)
    with pytest.raises(config_lib.ConfigError, match="crop-hw, batch-size: .* more than this machine's"):
        parse()
    machine_of(0)  # a system that does not say: no bound (nothing is refused on a guess)
    parse("--batch-size", "100000")


@pytest.mark.parametrize("argv, field, why", [
    # C4: a temperature of 1e-30 gives logits of 1e30 times the distance.
    (["--whole-image-weight", "1", "--whole-image-temperatures", "1e-30,0.1"], "whole-image-temperatures",
     "each must be in [0.001, 10]"),
    (["--whole-image-weight", "1", "--whole-image-temperatures", "0.1,1e4"], "whole-image-temperatures",
     "each must be in [0.001, 10]"),
    # C8: no pixel of a 160 x 160 crop is 1e6 px from another: no candidate, an inert objective.
    (["--whole-image-weight", "1", "--whole-image-min-radius", "1e6"], "whole-image-min-radius",
     "leaves group G (annulus 0..inf px) no candidate in a 160x160 crop (diagonal 225 px)"),
    # The local group's ring ends at its beta: a min radius beyond it empties that group alone.
    (["--whole-image-weight", "1", "--whole-image-min-radius", "100"], "whole-image-min-radius",
     "leaves group L"),
    (["--whole-image-weight", "1", "--whole-image-stride", "81"], "whole-image-stride",
     "at most half the smaller crop side (80 px)"),
    (["--eval-points", "10000000"], "eval-points", "must be in 0..65536"),
])
def test_options_that_make_the_objective_inert_or_unbounded_are_refused(argv, field, why):
    with pytest.raises(config_lib.ConfigError) as caught:
        parse(*argv)
    text = str(caught.value)
    assert text.startswith(f"{field}: ") and why in text and "\n" not in text, text


def test_the_meaningful_bounds_hold_their_edges_and_are_in_the_help():
    parse("--whole-image-weight", "1", "--whole-image-temperatures", "0.001,10")
    local_beta = min(s.beta for s in parse().strategy_list)
    parse("--whole-image-weight", "1", "--whole-image-min-radius", str(local_beta))  # a ring of radius beta
    parse("--whole-image-weight", "1", "--whole-image-stride", "80")
    parse("--whole-image-min-radius", "1e6")  # the objective is off: nothing made inert
    text = " ".join(config_lib.build_parser().format_help().split())
    for bound in ("each in [0.001, 10]", "below every group's outer radius and the crop's diagonal",
                  "1..half the smaller --crop-hw side", "must fit in this machine's", "0..65536"):
        assert bound in text, bound


def test_init_from_is_checked_by_its_grammar_at_parse_time():
    """B5, B6 in train.main --init-from: refused while parsing (before the data is built),
    and a random:N of another size than --n-dims too (no network needed to know it)."""
    for spec in ("random:32:99999999999999999999", "random:32:-1", "random:32:4294967296"):
        with pytest.raises(config_lib.ConfigError, match=r"^init-from: .*SEED in 0\.\.2\*\*32-1"):
            parse("--init-from", spec)
    with pytest.raises(config_lib.ConfigError, match="init-from: must have the run's 32 descriptor channels"):
        parse("--init-from", "random:16")
    assert parse("--init-from", "random:32:4294967295").init_from == "random:32:4294967295"


def test_relative_paths_are_stored_absolute(tmp_path, monkeypatch):
    """I1: --init-from base (and --data-root, --kitti-root) are stored as the folders they
    named where the run was started; random: and pretrained: specs are kept as typed."""
    monkeypatch.chdir(tmp_path)
    c = parse("--init-from", "base", "--data-root", "data", "--kitti-root", "kitti")
    assert c.init_from == str(tmp_path / "base")
    assert (c.data_root, c.kitti_root) == (str(tmp_path / "data"), str(tmp_path / "kitti"))
    assert parse("--init-from", "init:runs/a").init_from == f"init:{tmp_path / 'runs' / 'a'}"
    assert parse("--init-from", "pretrained:32D-GL").init_from == "pretrained:32D-GL"


def test_init_of_a_run_names_the_network_it_started_from_in_any_folder(tmp_path, monkeypatch):
    """I1: a run started with --init-from base in folder a is, from folder b (which holds
    another run called base), still the network of a/base; a run that stored a relative
    init_from (written before this fix) is refused naming the path, never resolved in the
    reader's folder."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    tiny_runs.save_tiny_sand_run(tmp_path / "a" / "base", seed=1)
    tiny_runs.save_tiny_sand_run(tmp_path / "b" / "base", seed=2)
    monkeypatch.chdir(tmp_path / "a")
    stored = parse("--init-from", "base", "--n-dims", "4").to_json()
    variables, _ = checkpoint.load(tmp_path / "a" / "base")
    checkpoint.save(tmp_path / "tuned", variables, {**stored, "n_dims": 4}, 0)
    monkeypatch.chdir(tmp_path / "b")
    info = models.load_model_spec(f"init:{tmp_path / 'tuned'}")
    got = info.variables
    want, _ = checkpoint.load(tmp_path / "a" / "base")
    other, _ = checkpoint.load(tmp_path / "b" / "base")
    kernel = lambda v: np.asarray(v["params"]["branch1"]["conv"]["kernel"])  # noqa: E731
    np.testing.assert_array_equal(kernel(got), kernel(want))
    assert not np.array_equal(kernel(got), kernel(other)) and info.kind == "init"
    checkpoint.save(tmp_path / "old", variables, {**stored, "n_dims": 4, "init_from": "base"}, 0)
    with pytest.raises(models.ModelSpecError, match="starts from the relative path 'base'"):
        models.load_model_spec(f"init:{tmp_path / 'old'}")


def test_a_run_stored_with_relative_paths_still_resumes_and_a_new_one_is_tied_to_its_folder(tmp_path, monkeypatch):
    """A config.json written before paths were stored absolute (relative --data-root and
    --init-from) still matches the same command rerun (its paths read in the current folder,
    as they were before: where it was started is not recorded). A run written now stores the
    absolute paths: the same relative flags from another folder name other data, and the run
    is refused instead of resumed on them."""
    import dataclasses

    from train import rundir

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    config = parse("--data-root", "data", "--init-from", "base")
    old = dataclasses.replace(config, data_root="data", init_from="base")  # as typed, as stored before
    assert rundir.prepare_workdir(old, tmp_path / "old") is False  # a new run: config.json written
    assert rundir.prepare_workdir(config, tmp_path / "old") is True  # the same command: resumed
    assert rundir.prepare_workdir(config, tmp_path / "new") is False
    monkeypatch.chdir(tmp_path / "b")
    with pytest.raises(config_lib.ConfigError, match=r"different config \(differs in: init_from, data_root\)"):
        rundir.prepare_workdir(parse("--data-root", "data", "--init-from", "base"), tmp_path / "new")
