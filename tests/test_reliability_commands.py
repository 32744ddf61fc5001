"""Issue 36, classes 1 and 6: the MODEL grammar's edge cases in every command that takes one.

``random:32:99999999999999999999`` (B6) was an OverflowError traceback in eval.distances,
eval.matching, eval.stereo, eval.odometry, describe, export, ``train.posenet --features`` and
``train.main --init-from``; ``random:32:-1`` (B5) and ``=random:8`` (BL0, an empty LABEL) were
accepted. Each is now one ``PROG: error:`` line, exit 2, refused by the string alone: no
network is built (``random_variables`` is made to fail here), no data set opened, nothing
written. A test of sand_jax.cli's rule (one line for bad input, a traceback for a bug).
"""

import importlib

import numpy as np
import pytest

from sand_jax import cli, models

SEED_BOUND = "SEED in 0..2**32-1"


def _commands(tmp_path, spec):
    """``{name: (module, argv, prefix of the error line)}``; every output under ``tmp_path``."""
    image = tmp_path / "x.png"
    if not image.exists():
        import cv2

        cv2.imwrite(str(image), np.zeros((32, 32, 3), np.uint8))
    out = tmp_path / "out"
    return {
        "eval.distances": ("eval.distances", [spec, "--out", out], "python -m eval.distances: error: "),
        "eval.matching": ("eval.matching", [spec, "--out", out], "python -m eval.matching: error: "),
        "eval.stereo": ("eval.stereo", [spec, "--out", out], "python -m eval.stereo: error: "),
        "eval.odometry": ("eval.odometry", ["--kitti-root", tmp_path, spec, "--out", out],
                          "python -m eval.odometry: error: "),
        "describe": ("sand_jax.__main__", ["describe", spec, image, "--out", out],
                     "python -m sand_jax describe: error: "),
        "export": ("sand_jax.__main__", ["export", spec, "--hw", "32,32", "--onnx", tmp_path / "m.onnx"],
                   "python -m sand_jax export: error: "),
        "train.posenet": ("train.posenet", ["--features", spec, "--workdir", out], "error: features: "),
        "train.main": ("train.main", ["--init-from", spec, "--workdir", out], "error: init-from: "),
    }


COMMANDS = ["eval.distances", "eval.matching", "eval.stereo", "eval.odometry", "describe", "export",
            "train.posenet", "train.main"]


@pytest.fixture
def no_network(monkeypatch):
    """Fails the test if a command builds a random network (the string alone must refuse)."""

    def built(*args):
        raise AssertionError(f"a network was built for {args}")

    monkeypatch.setattr(models, "_random_variables", built)


def _run(name, spec, tmp_path, capsys):
    """Runs the command; asserts that it wrote nothing under ``tmp_path``."""
    module, argv, prefix = _commands(tmp_path, spec)[name]
    before = sorted(tmp_path.rglob("*"))
    code = importlib.import_module(module).main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert sorted(tmp_path.rglob("*")) == before, err
    return code, err, prefix


@pytest.mark.parametrize("name", COMMANDS)
@pytest.mark.parametrize("spec", ["random:32:99999999999999999999", "random:32:-1", "random:32:4294967296",
                                  "random:-4", "random:32:1:2", "random:0"])
def test_random_specs_out_of_range_are_one_line_in_every_command(name, spec, tmp_path, capsys, no_network):
    """B6 (each command), B5 and their neighbours: one line naming the spec and the bound."""
    code, err, prefix = _run(name, spec, tmp_path, capsys)
    assert code == 2, err
    assert err.startswith(prefix) and f"'{spec}'" in err and SEED_BOUND in err, err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("name", ["eval.distances", "eval.matching", "eval.stereo", "eval.odometry"])
def test_an_empty_label_is_refused_in_every_labelled_command(name, tmp_path, capsys, no_network):
    """BL0: '=random:8' took the default label silently; ' G=random:8' would make a label with
    a space that no later --label or file name matches."""
    for arg, why in (("=random:8", "empty LABEL before '='"), (" G=random:8", "leading or trailing spaces")):
        code, err, prefix = _run(name, arg, tmp_path, capsys)
        assert code == 2 and err.startswith(prefix) and why in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("module, arg", [("eval.disparity", "=runs/x"), ("eval.posenet", "=runs/x"),
                                         ("eval.visualize", "=runs/x")])
def test_an_empty_label_is_refused_by_the_run_commands(module, arg, tmp_path, capsys):
    """BL0 in the commands that take [LABEL=]RUN (the same split_label)."""
    code = importlib.import_module(module).main([arg, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and f"python -m {module}: error: '=runs/x': empty LABEL" in err, err


def test_the_grammar_alone_accepts_the_bounds_and_refuses_past_them():
    """check_spec: the edges of random:N[:SEED] and of pretrained:NAME, reading nothing."""
    for good in ("random:1", f"random:{models.MAX_RANDOM_DIMS}", "random:8:0", "random:8:4294967295",
                 "pretrained:32D-GL", "pretrained:absent", "runs/x", "init:runs/x"):
        models.check_spec(good)
    for bad in ("random:", "random:8:", "random: 8", "random:+8", "random:8_0", "random:0x8", "random:８",
                f"random:{models.MAX_RANDOM_DIMS + 1}", "pretrained:../x", "pretrained:.hidden", "", " ", "init:"):
        with pytest.raises(models.ModelSpecError):
            models.check_spec(bad)
    with pytest.raises(models.ModelSpecError, match=r"seed must be an integer in \[0, 4294967296\)"):
        models.random_variables(8, -1)
    assert models.split_label("G=random:8") == ("G", "random:8")
    assert models.split_label("random:8") == ("", "random:8")
    assert models.split_label("a=b=c") == ("a", "b=c")  # the label ends at the first '='


def test_run_main_turns_input_errors_into_one_line_and_keeps_tracebacks_for_bugs(capsys, monkeypatch):
    """sand_jax.cli: a ValueError or OSError from anywhere beneath is one line and exit 2
    (a foreign ValueError keeps its type and the hint); codes map chosen types; a TypeError
    is a bug and propagates; SAND_JAX_TRACEBACK=1 propagates everything."""

    def bad_value():
        raise ValueError("line one\n  line two")

    def missing():
        raise FileNotFoundError(2, "No such file or directory", "/no/such")

    assert cli.run_main("prog", bad_value) == 2
    assert capsys.readouterr().err == ("prog: error: ValueError: line one line two "
                                       f"({cli.TRACEBACK_ENV}=1 shows where)\n")
    assert cli.run_main("prog", missing) == 2
    assert capsys.readouterr().err == "prog: error: /no/such: No such file or directory\n"
    assert cli.run_main("", lambda: (_ for _ in ()).throw(models.ModelSpecError("x: bad"))) == 2
    assert capsys.readouterr().err == "error: x: bad\n"  # the project's own: its message alone
    assert cli.run_main("prog", bad_value, codes={ValueError: 3}) == 3
    assert cli.run_main("prog", lambda: 5) == 5 and cli.run_main("prog", lambda: None) == 0
    with pytest.raises(TypeError):
        cli.run_main("prog", lambda: (_ for _ in ()).throw(TypeError("bug")))
    monkeypatch.setenv(cli.TRACEBACK_ENV, "1")
    with pytest.raises(ValueError):
        cli.run_main("prog", bad_value)
