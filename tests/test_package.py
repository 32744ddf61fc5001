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


def test_old_module_paths_are_the_moved_modules():
    import importlib

    import sand_jax.conv
    import sand_jax.protocol as protocol
    from sand_jax import onednn
    from sand_jax.conv import conv2d

    for old, new in sand_jax._MOVED.items():
        module = importlib.import_module(old)
        assert module is importlib.import_module(new) is sys.modules[old], old
        assert getattr(sand_jax, old.rpartition(".")[2]) is module, old
        assert module.__name__ == module.__spec__.name == new, old  # the module keeps its own spec
    assert conv2d is sand_jax.nn.conv.conv2d and sand_jax.conv is sand_jax.nn.conv
    assert onednn is sand_jax.nn.onednn and protocol is sand_jax.evaluation.protocol
    # the package re-exports keep their meaning: the function, not its module of the same name
    assert sand_jax.evaluation.dense_matching is sand_jax.dense_matching.dense_matching
    assert sand_jax.evaluation.keypoint_matching is sand_jax.keypoint_matching.keypoint_matching


def test_old_path_patches_reach_the_library(monkeypatch):
    import sand_jax.nn.onednn

    monkeypatch.setattr(sand_jax.onednn, "unavailable", lambda: "patched")
    assert sand_jax.nn.onednn.unavailable() == "patched"
