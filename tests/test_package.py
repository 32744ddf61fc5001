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
