"""``python -m sand_jax describe`` (``sand_jax.describe``): one ``.npz`` per image.

References: :func:`sand_jax.features` on the same images (batched as describe batches them,
so the compiled programs are shared), :func:`sand_jax.sample` at the stored keypoints.
"""

from __future__ import annotations

import numpy as np
import pytest

import sand_jax
from sand_jax import checkpoint, models
from sand_jax.__main__ import main
from sand_jax.data.formats import read_image, write_image

N_DIMS = 8
HW_A, HW_B = (40, 56), (33, 47)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """``photos/`` with three images of one size, two of another in ``sub/``, and a file
    that is no image."""
    root = tmp_path_factory.mktemp("describe") / "photos"
    (root / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        # smooth random blobs: corners for the detector, not just noise
        base = rng.random((HW_A[0] // 4, HW_A[1] // 4, 3))
        write_image(root / f"a{i}.png", np.kron(base, np.ones((4, 4, 1))))
    for i in range(2):
        write_image(root / "sub" / f"b{i}.png", rng.random((*HW_B, 3)))
    (root / "broken.png").write_bytes(b"not a png")
    (root / "notes.txt").write_text("not an image (ignored: not an image suffix)")
    return root


@pytest.fixture(scope="module")
def variables():
    return models.load_model_spec(f"random:{N_DIMS}").variables


def _reference(variables, paths):
    return np.asarray(sand_jax.features(variables, np.stack([read_image(p) for p in paths])))


def test_a_folder_gives_one_npz_per_image_and_exit_1_for_the_unreadable_one(folder, variables, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["describe", f"random:{N_DIMS}", str(folder), "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "skipped" in captured.err and str(folder / "broken.png") in captured.err
    assert "images" in captured.err  # the progress bar (one line per tenth off a terminal)
    summary = captured.out.strip().splitlines()[-1]
    assert summary.startswith("described 5 images") and "images/s" in summary
    assert "1 image skipped" in summary
    written = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.npz"))
    assert written == ["a0.npz", "a1.npz", "a2.npz", "sub/b0.npz", "sub/b1.npz"]
    for names in (["a0", "a1", "a2"], ["sub/b0", "sub/b1"]):
        ref = _reference(variables, [folder / f"{n}.png" for n in names])
        for n, r in zip(names, ref):
            with np.load(out / f"{n}.npz") as f:
                assert f["features"].dtype == np.float32
                np.testing.assert_allclose(f["features"], r, rtol=0, atol=1e-5 * np.abs(r).max())
                np.testing.assert_array_equal(f["image_hw"], r.shape[:2])
                assert int(f["stride"]) == 1


@pytest.fixture(scope="module")
def moderate_run(tmp_path_factory, variables):
    """A run directory whose network's outputs fit float16 (random init reaches ~1e6):
    the random-init weights with the final 1x1 kernel scaled by 1e-4."""
    run = tmp_path_factory.mktemp("run")
    scaled = {**variables, "params": {**variables["params"],
                                      "final": {"kernel": variables["params"]["final"]["kernel"] * 1e-4}}}
    checkpoint.save(run, scaled, {}, step=1)
    return run, scaled


def test_half_and_stride_through_a_glob(folder, moderate_run, tmp_path):
    run, scaled = moderate_run
    out = tmp_path / "out"
    pattern = str(folder / "sub" / "*.png")
    assert main(["describe", str(run), pattern, "--out", str(out), "--half", "--stride", "3", "--quiet"]) == 0
    ref = _reference(scaled, [folder / "sub" / "b0.png", folder / "sub" / "b1.png"])
    for i, r in enumerate(ref):
        with np.load(out / f"b{i}.npz") as f:  # relative to the pattern's folder
            feats = f["features"]
            assert feats.dtype == np.float16 and feats.shape == (11, 16, N_DIMS)  # ceil(33/3), ceil(47/3)
            np.testing.assert_allclose(feats.astype(np.float32), r[::3, ::3], rtol=1e-3, atol=1e-3 * np.abs(r).max())


def test_half_refuses_descriptors_beyond_float16(folder, tmp_path, capsys):
    out = tmp_path / "out"
    pattern = str(folder / "sub" / "*.png")
    assert main(["describe", f"random:{N_DIMS}", pattern, "--out", str(out), "--half", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.count("beyond float16") == 2 and "without --half" in err
    assert not list(out.rglob("*.npz"))  # nothing stored as inf


def test_keypoints_and_their_descriptors(folder, variables, tmp_path):
    out = tmp_path / "out"
    files = [str(folder / f"a{i}.png") for i in range(3)]
    assert main(["describe", f"random:{N_DIMS}", *files, "--out", str(out), "--keypoints", "20",
                 "--detector", "gftt", "--quiet"]) == 0
    ref = _reference(variables, files)
    for i, r in enumerate(ref):
        with np.load(out / f"a{i}.npz") as f:
            kp, desc, scores = f["keypoints"], f["descriptors"], f["scores"]
            assert 0 < len(kp) <= 20 and kp.shape[1] == 2 and desc.shape == (len(kp), N_DIMS)
            assert scores.shape == (len(kp),) and np.all(np.diff(scores) <= 0)  # strongest first
            assert "features" not in f
            expected = np.asarray(sand_jax.sample(r, kp))
            np.testing.assert_allclose(desc, expected, rtol=0, atol=1e-5 * np.abs(r).max())


def test_tiles_give_the_same_features(folder, variables, tmp_path):
    out = tmp_path / "out"
    files = [str(folder / "sub" / f"b{i}.png") for i in range(2)]
    assert main(["describe", f"random:{N_DIMS}", *files, "--out", str(out), "--tile", "128,128", "--quiet"]) == 0
    ref = _reference(variables, files)
    for i, r in enumerate(ref):
        with np.load(out / f"b{i}.npz") as f:
            np.testing.assert_allclose(f["features"], r, rtol=0, atol=1e-5 * np.abs(r).max())


def test_existing_outputs_are_kept_unless_forced(folder, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "b0.npz").write_bytes(b"the user's file")
    files = [str(folder / "sub" / f"b{i}.png") for i in range(2)]
    assert main(["describe", f"random:{N_DIMS}", *files, "--out", str(out), "--quiet"]) == 2
    assert "b0.npz exists; not overwritten" in capsys.readouterr().err
    assert (out / "b0.npz").read_bytes() == b"the user's file" and not (out / "b1.npz").exists()
    assert main(["describe", f"random:{N_DIMS}", *files, "--out", str(out), "--quiet", "--force"]) == 0
    with np.load(out / "b0.npz") as f:
        assert f["features"].shape == (*HW_B, N_DIMS)


@pytest.mark.parametrize("extra, message", [
    (["--stride", "0"], "positive integer"),
    (["--keypoints", "5", "--stride", "2"], "--stride applies to dense maps"),
    (["--tile", "8"], "two integers"),
    (["--tile", "1,1"], "--tile must be two integers (th, tw) of at least 128 px"),  # was 90 s for 64x64
    (["--tile", "127,500"], "of at least 128 px"),
    (["--keypoints", "1000000000"], "--keypoints must be 1..1000000"),  # was std::bad_alloc in ORB
    (["--batch-size", "100000"], "--batch-size must be 1..256"),
    (["--padding", "100000"], "--padding must be 0..512"),
    (["--detector", "sift"], "invalid choice"),
])
def test_bad_options_exit_2(folder, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        raise SystemExit(main(["describe", f"random:{N_DIMS}", str(folder / "a0.png"), "--out", str(out), *extra]))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "error:" in err and "\n" not in err and not out.exists()


def test_bad_inputs_exit_2(folder, tmp_path, capsys):
    out = tmp_path / "out"
    (tmp_path / "empty").mkdir()
    (tmp_path / "x.png").write_bytes(b"")
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "x.jpg").write_bytes(b"")
    cases = [
        ([str(tmp_path / "missing.png")], "no such image, folder or matching pattern"),
        ([str(tmp_path / "empty")], "a folder without images"),
        ([str(tmp_path / "nothing*.png")], "matches no file"),
        ([str(tmp_path / "x.png"), str(tmp_path / "y")], "would both be written as x.npz"),
    ]
    for inputs, message in cases:
        assert main(["describe", f"random:{N_DIMS}", *inputs, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and err.startswith("python -m sand_jax describe: error:") and "\n" not in err
    assert main(["describe", "random:x", str(folder / "a0.png"), "--out", str(out)]) == 2
    assert "random:N" in capsys.readouterr().err
    assert not out.exists()


def test_a_run_trained_with_l2_normalize_gets_unit_groups(folder, variables, tmp_path):
    """The descriptors its evaluation uses: each strategy's channels scaled to unit length."""
    run = tmp_path / "run"
    checkpoint.save(run, variables, {"l2_normalize": True, "strategies": ["G", "L"]}, step=3)
    out = tmp_path / "out"
    files = [str(folder / "sub" / f"b{i}.png") for i in range(2)]
    assert main(["describe", str(run), *files, "--out", str(out), "--quiet"]) == 0
    ref = _reference(variables, files)
    for i, r in enumerate(ref):
        with np.load(out / f"b{i}.npz") as f:
            got = f["features"]
        for group in (slice(0, 4), slice(4, 8)):  # two strategies share the 8 channels
            want = r[..., group] / np.linalg.norm(r[..., group], axis=-1, keepdims=True)
            np.testing.assert_allclose(got[..., group], want, atol=1e-5)


def test_python_m_sand_jax_exits_2_on_bad_arguments(tmp_path):
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "sand_jax", "describe", "random:4", str(tmp_path / "missing.png"),
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 2
    assert done.stderr.strip() == (
        f"python -m sand_jax describe: error: {tmp_path / 'missing.png'}: no such image, folder or matching pattern"
    )
    assert not (tmp_path / "out").exists()


def _float_tiff(path, image):
    import cv2

    assert cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1], np.float32))


def test_float_images_with_nan_or_another_range_are_skipped_and_named(folder, variables, tmp_path, capsys):
    """A NaN pixel in the middle of a batch was a traceback after earlier files were written; a
    0-255 float TIFF was clipped to 1 (90 % of its pixels) without a word. Both are now named
    and skipped, like an unreadable image; the others of their batch are described."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    good = read_image(folder / "sub" / "b0.png")
    nan = good.copy()
    nan[5, 7, 1] = np.nan
    write_image(inputs / "a0.png", good)  # two good images of HW_B: the batch of 2 compiled above
    _float_tiff(inputs / "a1.tif", nan)
    _float_tiff(inputs / "a2.tif", good * 255.0)
    write_image(inputs / "a3.png", read_image(folder / "sub" / "b1.png"))
    out = tmp_path / "out"
    assert main(["describe", f"random:{N_DIMS}", str(inputs), "--out", str(out), "--batch-size", "4", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"skipped {inputs / 'a1.tif'}: 1 of its" in err and "NaN or inf" in err
    assert f"skipped {inputs / 'a2.tif'}: a float image must lie in [0, 1], this one spans" in err
    assert "divide it by 255" in err and "not clipped" in err
    assert sorted(p.name for p in out.iterdir()) == ["a0.npz", "a3.npz"]
    ref = _reference(variables, [inputs / "a0.png", inputs / "a3.png"])
    for name, r in zip(("a0", "a3"), ref):
        with np.load(out / f"{name}.npz") as f:
            np.testing.assert_allclose(f["features"], r, rtol=0, atol=1e-5 * np.abs(r).max())


def test_an_output_folder_blocked_by_a_file_is_refused_before_anything(folder, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sub").write_text("the user's file, where describe wants the folder sub/")
    assert main(["describe", f"random:{N_DIMS}", str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"python -m sand_jax describe: error: {out / 'sub'}: cannot be created: "
                   f"{out / 'sub'} is a file, not a folder")
    assert sorted(p.name for p in out.iterdir()) == ["sub"]
    assert (out / "sub").read_text().startswith("the user's file")


def test_a_network_with_non_finite_features_is_refused_before_anything(folder, variables, tmp_path, capsys):
    """Finite but huge weights (a .pth scaled by 1e36): every feature is inf. It was stored
    with exit 0; now nothing is written and the one line says why."""
    run = tmp_path / "run"
    huge = {**variables, "params": {**variables["params"],
                                    "final": {"kernel": variables["params"]["final"]["kernel"] * 1e36}}}
    checkpoint.save(run, huge, {}, step=1)
    out = tmp_path / "out"
    files = [str(folder / "sub" / f"b{i}.png") for i in range(2)]
    assert main(["describe", str(run), *files, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m sand_jax describe: error: the network's features are not finite") and "\n" not in err
    assert "nothing written" in err
    assert not list(out.rglob("*.npz")) if out.exists() else True


def test_the_bounds_are_stated_in_the_help(capsys):
    with pytest.raises(SystemExit):
        main(["describe", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "at least 128 px" in text and "at most 1000000" in text and "at most 256" in text
