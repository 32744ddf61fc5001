"""``--source kitti:DIR`` / ``middlebury:DIR``: the readers on files written in those formats,
the CLIs' one-line errors, pooled scores against the metrics, and eval.disparity's input checks."""

import json
from pathlib import Path

import numpy as np
import pytest

from eval import disparity as eval_disparity
from eval import stereo as eval_stereo
from sand_jax import heads
from sand_jax.evaluation import metrics
from sand_jax.data import formats, stereo_sets
from sand_jax.data.record import DataError

H, W, SHIFT = 40, 80, 4


def _pair(rng):
    """A textured pair with disparity 4 (left(x) = right(x - 4)); 4x4 blocks so that OpenCV and
    the network see structure."""
    base = rng.uniform(size=(H // 4, (W + SHIFT) // 4))
    tex = np.kron(base, np.ones((4, 4)))[:, : W + SHIFT]
    right = tex[:, SHIFT:]
    left = tex[:, :W]
    return np.repeat(left[..., None], 3, 2), np.repeat(right[..., None], 3, 2)


def _kitti(root, n=2, seed=0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        left, right = _pair(rng)
        stem = f"{i:06d}_10"
        formats.write_image(root / "image_2" / f"{stem}.png", left)
        formats.write_image(root / "image_3" / f"{stem}.png", right)
        occ = np.full((H, W), float(SHIFT))
        occ[:, :2] = 0  # unknown
        noc = occ.copy()
        noc[:, 2:6] = 0  # "occluded": known in occ only
        formats.write_kitti_disparity(root / "disp_occ_0" / f"{stem}.png", occ)
        formats.write_kitti_disparity(root / "disp_noc_0" / f"{stem}.png", noc)
    return root


def _middlebury_scene(folder, seed=0):
    left, right = _pair(np.random.default_rng(seed))
    formats.write_image(folder / "im0.png", left)
    formats.write_image(folder / "im1.png", right)
    gt = np.full((H, W), float(SHIFT), np.float32)
    gt[:3, :] = np.inf
    formats.write_pfm(folder / "disp0.pfm", gt)
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :5] = 128  # occluded
    mask[:3] = 0
    formats.write_image(folder / "mask0nocc.png", mask)
    return folder


def test_kitti_reader(tmp_path):
    root = _kitti(tmp_path / "kitti")
    files = stereo_sets.list_pairs(f"kitti:{root}")
    assert [f.name for f in files] == ["000000_10", "000001_10"]
    pair = stereo_sets.read_pair(files[0])
    assert pair.left.shape == (H, W, 3) and pair.disparity.shape == (H, W)
    assert np.isnan(pair.disparity[:, :2]).all() and (pair.disparity[:, 2:] == SHIFT).all()
    assert not pair.nonocc[:, :6].any() and pair.nonocc[:, 6:].all()
    # noc only: nonocc is the same as all
    for f in (root / "disp_occ_0").iterdir():
        f.unlink()
    (root / "disp_occ_0").rmdir()
    pair = stereo_sets.read_pair(stereo_sets.list_pairs(f"kitti:{root}")[0])
    np.testing.assert_array_equal(pair.nonocc, np.isfinite(pair.disparity))
    # scaled by 1/2: the disparity halves, unknown pixels spread to their blocks
    half = stereo_sets.read_pair(stereo_sets.list_pairs(f"kitti:{root}")[0], scale=0.5)
    assert half.left.shape == (H // 2, W // 2, 3)
    np.testing.assert_allclose(half.disparity[:, 3:], SHIFT / 2)
    assert np.isnan(half.disparity[:, :3]).all()


def test_middlebury_reader_single_scene_and_folder(tmp_path):
    scene = _middlebury_scene((tmp_path / "set" / "Motor").resolve())
    _middlebury_scene(tmp_path / "set" / "Piano", seed=1)
    pair = stereo_sets.read_pair(stereo_sets.list_pairs(f"middlebury:{scene}")[0])
    assert pair.name == "Motor"
    assert np.isnan(pair.disparity[:3]).all() and (pair.disparity[3:] == SHIFT).all()
    assert not pair.nonocc[:, :5].any() and pair.nonocc[3:, 5:].all() and not pair.nonocc[:3].any()
    names = [f.name for f in stereo_sets.list_pairs(f"middlebury:{tmp_path / 'set'}")]
    assert names == ["Motor", "Piano"]


def test_reader_errors(tmp_path):
    root = _kitti(tmp_path / "kitti")
    with pytest.raises(DataError, match="kitti:DIR or middlebury:DIR"):
        stereo_sets.parse_spec("eth3d:x")
    (root / "image_3" / "000001_10.png").unlink()
    with pytest.raises(DataError, match="missing image"):
        stereo_sets.list_pairs(f"kitti:{root}")
    formats.write_image(root / "image_3" / "000001_10.png", np.zeros((H, W + 2, 3)))
    with pytest.raises(DataError, match="differ in size"):
        stereo_sets.read_pair(stereo_sets.list_pairs(f"kitti:{root}")[1])
    (root / "image_3" / "000001_10.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="could not decode"):
        stereo_sets.read_pair(stereo_sets.list_pairs(f"kitti:{root}")[1])
    scene = _middlebury_scene(tmp_path / "mb")
    (scene / "disp0.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(DataError, match="not a PFM"):
        stereo_sets.read_pair(stereo_sets.list_pairs(f"middlebury:{scene}")[0])
    with pytest.raises(DataError, match="neither a Middlebury scene"):
        stereo_sets.list_pairs(f"middlebury:{tmp_path / 'kitti'}")


def test_pooled_scores_equal_the_metrics_on_one_pair():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 20, size=(6, 9))
    gt[0, :3] = np.nan
    nonocc = rng.uniform(size=gt.shape) < 0.7
    pred = gt + rng.normal(scale=3, size=gt.shape)
    valid = rng.uniform(size=gt.shape) < 0.8
    pooled = eval_stereo.Pooled()
    pooled.add(pred, valid, gt, nonocc)
    s = pooled.scores()
    for name, mask in (("all", np.isfinite(gt)), ("nonocc", nonocc & np.isfinite(gt))):
        rates = metrics.bad_pixel_rates(pred, gt, thresholds=(1, 2, 3, 4), gt_valid=mask, pred_valid=valid)
        epe, density = metrics.end_point_error(pred, gt, gt_valid=mask, pred_valid=valid)
        np.testing.assert_allclose([s[name][f"bad_{t}"] for t in (1, 2, 3, 4)], rates)
        assert s[name]["epe"] == pytest.approx(epe) and s[name]["density"] == pytest.approx(density)
        assert s[name]["d1"] == pytest.approx(heads.d1_error(pred, gt, mask, valid))
    # two pairs pool their pixels: the same as one pair of both side by side
    both = eval_stereo.Pooled()
    both.add(pred[:, :4], valid[:, :4], gt[:, :4], nonocc[:, :4])
    both.add(pred[:, 4:], valid[:, 4:], gt[:, 4:], nonocc[:, 4:])
    for name in ("all", "nonocc"):
        for key, value in s[name].items():
            assert both.scores()[name][key] == pytest.approx(value)


def test_eval_stereo_scores_a_kitti_folder_and_a_middlebury_scene(tmp_path, capsys):
    root = _kitti(tmp_path / "kitti")
    out = tmp_path / "out"
    assert eval_stereo.main(["random:8", "--source", f"kitti:{root}", "--method", "wta,sgm", "--no-random-init",
                             "--out", str(out)]) == 0
    result = json.loads((out / "stereo.json").read_text())
    assert result["pairs"] == ["000000_10", "000001_10"] and result["max_disparity"] == 16
    assert set(result["methods"]) == {"random-init 8D", "random-init 8D: SGM", "StereoBM", "StereoSGBM",
                                      "StereoBM, filled", "StereoSGBM, filled"}
    for scores in result["methods"].values():
        for mask in ("all", "nonocc"):
            assert {"bad_1", "bad_2", "bad_4", "epe", "density"} <= set(scores[mask])
    assert result["gt_pixels"] == 2 * H * (W - 2) and result["nonocc_pixels"] == 2 * H * (W - 6)
    assert set(result["per_pair"]) == {"000000_10", "000001_10"}
    assert (out / "stereo_random-init_8D_SGM.png").exists()
    # A pure 4 px shift of a block texture: random features are ambiguous inside the flat
    # blocks, which SGM's smoothness resolves better than WTA.
    wta, sgm = result["methods"]["random-init 8D"]["nonocc"], result["methods"]["random-init 8D: SGM"]["nonocc"]
    assert sgm["bad_2"] < wta["bad_2"] and sgm["epe"] < wta["epe"]
    scene = _middlebury_scene(tmp_path / "mb")
    assert eval_stereo.main(["random:8", "--source", f"middlebury:{scene}", "--no-random-init"]) == 0
    assert "middlebury:" in capsys.readouterr().out


def test_eval_stereo_source_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    def broken_png(root):
        (root / "disp_noc_0" / "000001_10.png").write_bytes(b"\x89PNG broken")

    def other_size(root):
        formats.write_image(root / "image_3" / "000001_10.png", np.zeros((H, W - 8, 3)))

    def missing(root):
        (root / "image_2" / "000000_10.png").unlink()

    def broken_pfm(root):
        scene = _middlebury_scene(root / "scene")
        (scene / "disp0.pfm").write_bytes(b"Pf\n80 40\n-1.0\n" + b"\x00" * 16)  # truncated

    cases = [(broken_png, "kitti", "could not decode"), (other_size, "kitti", "differ in size"),
             (missing, "kitti", "missing image"), (broken_pfm, "middlebury", "truncated PFM"),
             (None, "kitti", "is not a folder"), (None, "eth3d", "kitti:DIR or middlebury:DIR")]
    for i, (damage, kind, message) in enumerate(cases):
        root = _kitti(tmp_path / f"set{i}", n=2)
        if damage is not None:
            damage(root)
        path = root / "scene" if kind == "middlebury" else (root if damage else tmp_path / "nowhere")
        out = tmp_path / f"out{i}"
        assert eval_stereo.main(["random:8", "--source", f"{kind}:{path}", "--no-random-init", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("python -m eval.stereo: error:") and "\n" not in err, err
        assert message in err, (message, err)
        assert not out.exists()
    assert eval_stereo.main(["random:8", "--method", "wta,bogus"]) == 2
    assert "--method" in capsys.readouterr().err


def _fake_runs(monkeypatch, task="segmentation"):
    """Runs without a checkpoint: heads.load_run stubbed, the "features" ``(I, 1 - I)`` (six
    channels whose direction varies with the intensity, as a cosine cost needs), the hourglass a
    constant 0 (the plumbing under test is the same for a real head)."""
    from sand_jax import heads, models
    from sand_jax.heads import inference

    config = {"task": task, "n_dims": 6, "max_disparity": 16}
    monkeypatch.setattr(eval_disparity.heads, "load_run", lambda spec: heads.HeadRun(
        models.Model(None, "run", str(spec), Path(spec).absolute().name, config, (6,)), None))
    monkeypatch.setattr(inference, "head_from_config", lambda *a, **k: None)
    monkeypatch.setattr(eval_disparity.heads, "predict", lambda net, head, f1, f2, skip: np.zeros(f1.shape[:2], np.float32))
    monkeypatch.setattr(models.Model, "dense", lambda self, image, **k: np.concatenate([image, 1 - image], -1).astype(np.float32))


@pytest.mark.parametrize("argv,message", [
    (["--seed", "-1"], "--seed must be >= 0"),  # issue 29 E1
    (["--scale", "0.01"], "below the 32 px"),  # E4: was a cv2.error from StereoBM
    (["--no-middlebury", "--rendered-pairs", "0"], "nothing to evaluate"),  # E3: was exit 0
    (["--method", "hourglass"], "--method"),
])
def test_eval_disparity_refuses_bad_options(tmp_path, capsys, argv, message):
    (tmp_path / "run").mkdir()
    assert eval_disparity.main([str(tmp_path / "run"), *argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err, err
    assert not (tmp_path / "out").exists()


def test_eval_disparity_refuses_duplicate_labels(tmp_path, capsys, monkeypatch):  # issue 29 E2
    _fake_runs(monkeypatch)
    for name in ("a/run", "b/run", "x", "y"):
        (tmp_path / name).mkdir(parents=True)
    for runs in ([str(tmp_path / "a/run"), str(tmp_path / "b/run")], [f"A={tmp_path / 'x'}", f"A={tmp_path / 'y'}"]):
        assert eval_disparity.main([*runs, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert "labelled" in err and "\n" not in err, err
        assert not (tmp_path / "out").exists()


def test_eval_disparity_scores_a_source(tmp_path, capsys, monkeypatch):
    _fake_runs(monkeypatch)  # a segmentation run: the source's rows are OpenCV's only
    root = _kitti(tmp_path / "kitti", n=1)
    out = tmp_path / "out"
    assert eval_disparity.main([str(tmp_path / "kitti"), "--no-middlebury", "--rendered-pairs", "0",
                                "--source", f"kitti:{root}", "--out", str(out)]) == 0
    src = json.loads((out / "disparity.json").read_text())["sources"][f"kitti:{root}"]
    assert set(src["methods"]) == {"StereoBM", "StereoSGBM", "StereoBM, filled", "StereoSGBM, filled"}
    for s in src["methods"].values():
        assert {"epe", "bad_1", "bad_2", "bad_3", "d1", "density"} <= set(s["all"])
    (root / "image_3" / "000000_10.png").write_bytes(b"")
    assert eval_disparity.main([str(tmp_path / "kitti"), "--no-middlebury", "--rendered-pairs", "0",
                                "--source", f"kitti:{root}", "--out", str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "000000_10.png" in err and "\n" not in err
    assert not (tmp_path / "out2").exists()


def test_eval_disparity_sgm_rows_beside_the_hourglass(tmp_path, monkeypatch):
    _fake_runs(monkeypatch, task="disparity")
    root = _kitti(tmp_path / "kitti", n=1)
    (tmp_path / "run").mkdir()
    out = tmp_path / "out"
    assert eval_disparity.main([f"R={tmp_path / 'run'}", "--scale", "0.1", "--rendered-pairs", "0", "--method", "wta,sgm",
                                "--source", f"kitti:{root}", "--no-baselines", "--out", str(out)]) == 0
    results = json.loads((out / "disparity.json").read_text())
    rows = {"R: hourglass", "R: WTA", "R: SGM"}
    assert set(results["middlebury"]["methods"]) == rows
    src = results["sources"][f"kitti:{root}"]["methods"]
    assert set(src) == rows
    # intensity "features" on a 4 px shift of a block texture: SGM finds it better than WTA
    assert src["R: SGM"]["nonocc"]["bad_2"] < src["R: WTA"]["nonocc"]["bad_2"]
    assert src["R: hourglass"]["all"]["epe"] == pytest.approx(SHIFT)  # the stub's constant 0


def test_row_names_say_the_cost_where_it_is_not_the_descriptors():
    from eval import stereo as stereo_eval
    from sand_jax import sgm

    census = sgm.SGMParams(cost="census")
    assert [stereo_eval.method_name(m, sgm.DEFAULT_PARAMS) for m in ("wta", "sgm", "sgm-raw")] == [
        "WTA", "SGM", "SGM (no refinement)"]
    assert [stereo_eval.method_name(m, census) for m in ("sgm", "sgm-raw")] == [
        "SGM (census)", "SGM (census, no refinement)"]
