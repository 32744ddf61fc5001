"""Every eval script end to end on a tiny random checkpoint, in-process (one compilation per
image size for the whole module), plus the exit status 2 paths for bad input."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from eval import common
from eval import distances as distances_script
from eval import matching as matching_script
from eval import stereo as stereo_script
from eval import visualize as visualize_script
from sand_jax import checkpoint, models

# Every image is 50 x 74 (Middlebury at scale 0.1, homography crops of the same size), and the
# negatives are the default 10 as in test_evaluation: one compiled network and miner in all.
DATA = ["--middlebury-scale", "0.1", "--crop", "50", "74", "--points", "80", "--photos", "chelsea"]
N_DIMS = 8


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    # The very variables of the random:8 pseudo-model (cached), saved as a two-group G+L run:
    # the random-init row must then reproduce the checkpoint's row exactly.
    variables = models.random_variables(N_DIMS, 0)
    path = tmp_path_factory.mktemp("runs") / "tiny_gl"
    checkpoint.save(path, variables, {"strategies": ["G", "L"], "preset": "32D-GL"}, step=3)
    return path


def _png(path):
    image = cv2.imread(str(path))
    assert image is not None, f"{path} is not a decodable PNG"
    assert image.ndim == 3 and min(image.shape[:2]) > 20
    return image


def test_distances(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = distances_script.main([f"GL={run_dir}", *DATA, "--source", "photos", "--source-pairs", "1",
                                "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    for label in ("GL", "random-init 8D", "ORB", "SIFT", "patches"):
        assert label in printed
    result = json.loads((out / "distances.json").read_text())
    assert set(result["sets"]) == {"middlebury", "homography", "photos"}
    assert result["sets"]["photos"]["image_hw"] == [50, 74]
    rows = result["sets"]["middlebury"]["rows"]
    assert rows["GL"] == rows["random-init 8D"]  # same weights, same points and negatives
    assert rows["GL"]["n_pos"] == 160 and rows["GL"]["global_n_neg"] == 1600
    assert 0 <= rows["SIFT"]["local_auc"] <= 100 and rows["ORB"]["mu_pos"] is None
    assert result["models"][0]["mining"] == "G+L" and result["models"][0]["step"] == 3
    assert "| GL | 8 | G+L |" in (out / "distances.md").read_text()


def test_matching(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = matching_script.main([str(run_dir / "checkpoints" / "3"), *DATA, "--max-queries", "30",
                               "--keypoints", "40", "--no-random-init", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "tiny_gl@3" in printed and "MMA@1" in printed
    result = json.loads((out / "matching.json").read_text())
    dense = result["dense"]["middlebury"]["tiny_gl@3"]
    assert dense["n"] == 60 and len(dense["global_pck"]) == 5
    assert all(a <= b for a, b in zip(dense["global_pck"], dense["global_pck"][1:]))
    kp = result["keypoints"]["SIFT"]
    assert len(kp["mma"]) == 10 and len(kp["homography_accuracy"]) == 3
    _png(out / "matching_pck.png")


def test_stereo(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = stereo_script.main([str(run_dir), "--scale", "0.1", "--lr-check", "1", "--subpixel",
                             "--no-random-init", "--out", str(out)])
    assert rc == 0
    assert "StereoSGBM" in capsys.readouterr().out
    result = json.loads((out / "stereo.json").read_text())
    assert result["max_disparity"] == 16 and result["image_hw"] == [50, 74]
    for label in ("tiny_gl", "StereoBM", "StereoSGBM"):
        scores = result["methods"][label]["all"]
        assert scores["bad_1"] >= scores["bad_2"] >= scores["bad_4"]
        assert 0 < scores["density"] <= 100
        _png(out / f"stereo_{label}.png")
    assert result["nonocc_pixels"] < result["gt_pixels"]


def test_visualize(run_dir, tmp_path, capsys):
    source = tmp_path / "source.png"
    cv2.imwrite(str(source), np.random.default_rng(0).integers(0, 255, (50, 74, 3), dtype=np.uint8))
    out = tmp_path / "vis"
    rc = visualize_script.main([str(run_dir), "--out", str(out), "--image", str(source), *DATA,
                                "--max-queries", "20", "--no-baselines"])
    assert rc == 0
    printed = capsys.readouterr().out
    for name in ("features_tiny_gl.png", "distances_tiny_gl.png", "pck.png"):
        assert f"wrote {out / name}" in printed
        _png(out / name)
    # source | all channels | group G | group L
    assert _png(out / "features_tiny_gl.png").shape[1] > 4 * 74


def test_bad_inputs_exit_with_status_2(run_dir, tmp_path, capsys, monkeypatch):
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    garbage = tmp_path / "garbage.png"
    garbage.write_text("not an image")
    cases = [
        (distances_script, [str(tmp_path / "missing")]),
        (matching_script, [str(not_a_run)]),
        (stereo_script, [str(garbage)]),  # a file that is no PyTorch checkpoint
        (distances_script, ["random:x"]),
        (distances_script, [str(run_dir), "--source", "nosuch"]),
        (distances_script, [str(run_dir), "--photos", str(garbage)]),
        (visualize_script, [str(run_dir), "--out", str(tmp_path / "v"), "--image", str(garbage)]),
    ]
    for script, argv in cases:
        assert script.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error:" in err, err
    # a checkpoint written by another format version
    old = tmp_path / "old_run"
    monkeypatch.setattr(checkpoint, "FORMAT_VERSION", 999)
    checkpoint.save(old, models.random_variables(N_DIMS, 0), {}, step=1)
    monkeypatch.undo()
    assert distances_script.main([str(old)]) == 2
    assert "version" in capsys.readouterr().err


def test_command_line_entry_point_reports_bad_paths(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "eval.distances", str(tmp_path / "nope")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("python -m eval.distances: error:")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_pytorch_checkpoint_loads_as_the_same_network(run_dir, tmp_path):
    torch = pytest.importorskip("torch")
    variables = models.random_variables(N_DIMS, 0)
    state = {}
    for key, collection, path, kind in checkpoint.torch_key_map():
        value = variables[collection]
        for p in path:
            value = value[p]
        value = np.array(value)  # a writable copy for torch
        state[f"branch.{key}"] = torch.from_numpy(
            np.ascontiguousarray(value.transpose(3, 2, 0, 1) if kind == "conv" else value)
        )
    pth = tmp_path / "published_8D.pth"
    torch.save({"model": state}, pth)
    published = common.load_model(f"pub={pth}")
    trained = common.load_model(str(run_dir))
    assert (published.label, published.n_dims, trained.group_names) == ("pub", N_DIMS, ("G", "L"))
    image = np.random.default_rng(0).uniform(size=(50, 74, 3)).astype(np.float32)
    np.testing.assert_allclose(published.dense(image), trained.dense(image), rtol=1e-5, atol=1e-5)


def test_init_spec_rebuilds_the_runs_own_step0_network(tmp_path, capsys):
    import jax

    import sand_jax
    from train.config import TrainConfig, resolve

    config = resolve(TrainConfig(n_dims=N_DIMS, strategies=("G", "L"), seed=3))
    trained = models.random_variables(N_DIMS, 0)  # stands in for trained weights
    run = tmp_path / "run"
    checkpoint.save(run, trained, config.to_json(), step=5)
    model = common.load_model(f"init:{run}")
    # Independently: train.main initialises from the first half of the split seed key and
    # scales the final kernel by descriptor_init_scale.
    expected = sand_jax.init(jax.random.split(jax.random.key(3))[0], N_DIMS)
    for path, value in jax.tree_util.tree_leaves_with_path(expected):
        got = model.variables
        for k in path:
            got = got[k.key]
        scale = config.descriptor_init_scale if "final" in str(path) else 1.0
        np.testing.assert_allclose(got, np.asarray(value) * scale, rtol=1e-6, err_msg=str(path))
    assert model.label == "init of run" and model.group_sizes == (4, 4)
    assert distances_script.main([f"init:{tmp_path / 'nosuch'}"]) == 2
    assert "no such run directory" in capsys.readouterr().err
