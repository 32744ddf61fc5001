"""ONNX and StableHLO export (``sand_jax.export``, ``python -m sand_jax export``).

The reference is :func:`sand_jax.features` on the same weights, loaded from a published-format
PyTorch checkpoint written here by the twin (``tests/torch_twin.py``). An ONNX conversion takes
about 16 s on one idle core, so the module makes exactly two (one through the command line,
one through the library), at two odd sizes, and shares them.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("jax2onnx")
ort = pytest.importorskip("onnxruntime")

import jax  # noqa: E402

import sand_jax  # noqa: E402
from sand_jax import export, models  # noqa: E402
from sand_jax.__main__ import main  # noqa: E402

import torch_twin  # noqa: E402

N_DIMS = 8
HW_CLI = (45, 67)  # odd sizes: every resize and floor of the network is exercised
HW_LIB = (37, 53)


def _rel(out, ref):
    return float(np.max(np.abs(out - ref)) / np.max(np.abs(ref)))


def _images(b, hw, seed):
    return np.random.default_rng(seed).random((b, *hw, 3), dtype=np.float32)


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """A published-format ``.pt`` of the twin with random weights, and its variables."""
    root = tmp_path_factory.mktemp("export")
    path = root / "sand8.pt"
    torch_twin.save_published(torch_twin.make(N_DIMS, seed=5, pool_fallback=True), path)
    model = models.load_model_spec(str(path))
    assert model.kind == "torch" and model.n_dims == N_DIMS
    return root, path, model.variables


@pytest.fixture(scope="module")
def onnx_files(published):
    """``{hw: path}``: one model written by the command line (symbolic batch), one by the
    library (batch fixed at 2)."""
    root, pt, variables = published
    cli_path = root / "cli.onnx"
    assert main(["export", str(pt), "--onnx", str(cli_path), "--hw", "45,67"]) == 0
    lib_path = export.export_onnx(variables, root / "lib.onnx", hw=HW_LIB, batch=2)
    return {HW_CLI: cli_path, HW_LIB: lib_path}


def test_onnxruntime_equals_features_at_two_odd_sizes(published, onnx_files):
    _, _, variables = published
    for hw, batch in ((HW_CLI, 3), (HW_LIB, 2)):
        session = ort.InferenceSession(str(onnx_files[hw]), providers=["CPUExecutionProvider"])
        (inp,), (out,) = session.get_inputs(), session.get_outputs()
        assert (inp.name, out.name) == ("images", "features")
        assert inp.type == out.type == "tensor(float)"
        assert list(inp.shape)[1:] == [*hw, 3] and list(out.shape)[1:] == [*hw, N_DIMS]
        x = _images(batch, hw, seed=hw[0])
        got = session.run(None, {"images": x})[0]
        ref = np.asarray(sand_jax.features(variables, x))
        assert got.shape == ref.shape == (batch, *hw, N_DIMS)
        assert _rel(got, ref) < 1e-4


def test_the_batch_is_symbolic_by_default_and_fixed_with_batch(onnx_files):
    cli = ort.InferenceSession(str(onnx_files[HW_CLI]), providers=["CPUExecutionProvider"])
    assert isinstance(cli.get_inputs()[0].shape[0], str)  # any B
    assert cli.run(None, {"images": _images(1, HW_CLI, 0)})[0].shape == (1, *HW_CLI, N_DIMS)
    lib = ort.InferenceSession(str(onnx_files[HW_LIB]), providers=["CPUExecutionProvider"])
    assert lib.get_inputs()[0].shape[0] == 2


def test_stablehlo_round_trip(published, tmp_path):
    _, pt, variables = published
    path = tmp_path / "sand.jaxexport"
    assert main(["export", str(pt), "--stablehlo", str(path), "--hw", "45x67"]) == 0
    exported = jax.export.deserialize(bytearray(path.read_bytes()))
    assert str(export.load_stablehlo(path).in_avals) == str(exported.in_avals) == "(ShapedArray(float32[B,45,67,3]),)"
    x = _images(3, HW_CLI, seed=HW_CLI[0])  # the ONNX test's batch: features is compiled already
    ref = np.asarray(sand_jax.features(variables, x))
    for batch in (3, 1):  # the batch is symbolic: one program serves both
        got = np.asarray(exported.call(x[:batch]))
        assert got.shape == (batch, *HW_CLI, N_DIMS)
        assert _rel(got, ref[:batch]) < 1e-4


def test_dynamic_spatial_size_is_refused_with_the_reason(published, tmp_path, capsys):
    _, pt, variables = published
    target = tmp_path / "x.onnx"
    assert main(["export", str(pt), "--onnx", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m sand_jax export: error: dynamic spatial size is not supported")
    assert "align-corners" in err and "\n" not in err and not target.exists()
    # What the message claims: jax.export itself cannot trace a symbolic H, W.
    h, w = jax.export.symbolic_shape("h, w")
    forward = jax.jit(export.network_function(variables))
    with pytest.raises(Exception, match="inconclusive"):
        jax.export.export(forward)(jax.ShapeDtypeStruct((1, h, w, 3), np.float32))


def test_an_existing_output_is_not_overwritten_without_force(published, tmp_path, capsys):
    _, pt, _ = published
    target = tmp_path / "mine.jaxexport"
    target.write_bytes(b"the user's file")
    assert main(["export", str(pt), "--stablehlo", str(target), "--hw", "33,35"]) == 2
    assert "exists; not overwritten" in capsys.readouterr().err
    assert target.read_bytes() == b"the user's file"
    assert main(["export", str(pt), "--stablehlo", str(target), "--hw", "33,35", "--force"]) == 0
    assert export.load_stablehlo(target).out_avals[0].shape[1:] == (33, 35, N_DIMS)


def test_dims_none_fixes_the_batch(published, tmp_path, capsys):
    _, pt, _ = published
    target = tmp_path / "fixed.jaxexport"
    assert main(["export", str(pt), "--stablehlo", str(target), "--hw", "33,35", "--dims", "none"]) == 0
    assert "images (1, 33, 35, 3) -> features (1, 33, 35, 8)" in capsys.readouterr().out
    assert export.load_stablehlo(target).in_avals[0].shape == (1, 33, 35, 3)


@pytest.mark.parametrize("argv, message", [
    (["export", "random:4", "--hw", "8,8"], "nothing to write"),
    (["export", "random:4", "--onnx", "a.onnx", "--hw", "8"], "expected two integers"),
    (["export", "random:4", "--onnx", "a.onnx", "--hw", "0,8"], "positive"),
    (["export", "random:0", "--onnx", "a.onnx", "--hw", "8,8"], "random:N"),
    (["export", "no/such/run", "--onnx", "a.onnx", "--hw", "8,8"], "no such run directory"),
    (["export", "random:4", "--onnx", "same", "--stablehlo", "same", "--hw", "8,8"], "are one file"),
    (["export", "random:4", "--onnx", "s.bin", "--stablehlo", "./s.bin", "--hw", "8,8", "--force"], "are one file"),
    (["export", "random:4", "--onnx", "d/s.bin", "--stablehlo", "d/../d/s.bin", "--hw", "8,8"], "its folder d does not exist"),
    (["export", "random:4", "--onnx", "a.onnx", "--hw", "8,8", "--dims", "B,H,W"], "dynamic spatial size is not supported"),
    (["export", "random:4", "--onnx", "a.onnx", "--hw", "8,8", "--dims", "C"], "--dims must be"),
    (["export", "random:4", "--onnx", "a.onnx", "--hw", "8,8", "--dims", "B", "--batch", "2"], "contradicts"),
])
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        raise SystemExit(main(argv))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "error:" in err and message in err and "\n" not in err
    assert not list(tmp_path.iterdir())  # nothing written
