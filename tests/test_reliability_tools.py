"""Reliability cases of issue 29 whose module's own test file belongs to another part of the
project (``sand_jax.heads.cost_volume``, tested in ``tests/test_heads.py``): each bad argument
is a ValueError of one line naming it, never a silent truncation."""

from __future__ import annotations

import numpy as np
import pytest

from sand_jax import heads
from sand_jax.heads.cost_volume import downsample_features


@pytest.mark.parametrize("kwargs, name", [
    (dict(max_disparity=4.7), "max_disparity"),  # was silently 4
    (dict(max_disparity=8.0), "max_disparity"),
    (dict(max_disparity=float("inf")), "max_disparity"),  # was an OverflowError
    (dict(max_disparity=float("nan")), "max_disparity"),
    (dict(max_disparity=True), "max_disparity"),
    (dict(max_disparity=8, downsample=2.5), "downsample"),
])
def test_cost_volume_refuses_non_integer_sizes(kwargs, name):
    f = np.zeros((8, 8, 2), np.float32)
    kwargs = dict(downsample=4) | kwargs
    with pytest.raises(ValueError, match=f"cost_volume: {name} must be an integer") as e:
        heads.cost_volume(f, f, **kwargs)
    assert "\n" not in str(e.value)
    assert heads.cost_volume(f, f, np.int64(8), downsample=4).shape == (2, 2, 2, 4)


def test_downsample_features_refuses_a_non_integer_factor():
    with pytest.raises(ValueError, match="factor must be an integer, got 2.5"):
        downsample_features(np.zeros((1, 8, 8, 2), np.float32), 2.5)


# ------------------------------------------------------------------ python -m sand_jax export
# (here, not in tests/test_export.py, which needs torch, jax2onnx and onnxruntime: these
# refusals come before any conversion and must hold without them)


def test_export_refuses_one_file_under_two_names_even_with_force(tmp_path, capsys):
    """``--onnx out/s.bin --stablehlo out/./s.bin`` wrote the ONNX then stopped on "exists";
    with --force the ONNX was silently replaced. Resolved paths are compared first."""
    import os

    from sand_jax.__main__ import main

    out = tmp_path / "out"
    out.mkdir()
    mine = out / "s.bin"
    mine.write_bytes(b"the user's file")
    os.symlink(mine, out / "link.bin")
    for second, force in ((str(out) + "/./s.bin", ["--force"]), (str(out / "link.bin"), ["--force"]),
                          (str(out / "sub" / ".." / "s.bin"), ["--force"])):
        argv = ["export", "random:4", "--onnx", str(mine), "--stablehlo", second, "--hw", "8,8", *force]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("python -m sand_jax export: error:") and "\n" not in err
        assert ("are one file" in err) or ("does not exist" in err), err
    assert mine.read_bytes() == b"the user's file"
    assert sorted(p.name for p in out.iterdir()) == ["link.bin", "s.bin"]  # no temporary left
