"""The package entry point: lazy submodules (PEP 562), so ``import sand_jax`` stays light."""

import subprocess
import sys

import sand_jax


def test_import_sand_jax_loads_no_orbax_opencv_or_grain():
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import sand_jax"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    imported = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in proc.stderr.splitlines() if "|" in line}
    assert not imported & {"orbax", "cv2", "grain", "skimage"}, imported & {"orbax", "cv2", "grain", "skimage"}


def test_every_public_name_resolves():
    for name in sand_jax.__all__:
        assert getattr(sand_jax, name) is not None
    assert "checkpoint" in dir(sand_jax)
    try:
        sand_jax.no_such_thing
    except AttributeError as e:
        assert "no_such_thing" in str(e)
    else:
        raise AssertionError("an unknown attribute must raise AttributeError")


def test_moved_flat_paths_are_gone():
    """One import path per module: the flat paths of the nn/ and evaluation/ modules are
    ordinary missing modules (no alias, no finder on sys.meta_path, also after a reload)."""
    import importlib

    import pytest

    for old in ("sand_jax.conv", "sand_jax.onednn", "sand_jax.protocol", "sand_jax.metrics", "sand_jax.baselines"):
        with pytest.raises(ModuleNotFoundError, match=f"No module named '{old}'"):
            importlib.import_module(old)
        assert not hasattr(sand_jax, old.rpartition(".")[2]), old
    importlib.reload(sand_jax)
    assert not [f for f in sys.meta_path if type(f).__module__.startswith("sand_jax")]
    proc = subprocess.run([sys.executable, "-m", "sand_jax.protocol"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "No module named sand_jax.protocol" in proc.stderr, proc.stderr[-500:]


def test_submodules_load_from_the_one_public_list():
    import importlib

    # every submodule named in __all__ is the module of its own path; the scoring functions of
    # the evaluation package do not shadow their modules
    for name in sand_jax.__all__:
        value = getattr(sand_jax, name)
        if type(value).__name__ == "module":
            assert value is importlib.import_module(f"sand_jax.{name}"), name
    assert sand_jax.evaluation.dense_matching is importlib.import_module("sand_jax.evaluation.dense_matching")
    assert sand_jax.evaluation.keypoint_matching is importlib.import_module("sand_jax.evaluation.keypoint_matching")
    assert sand_jax.evaluation.score_dense_matching is sand_jax.evaluation.dense_matching.score_dense_matching
