"""train.disparity: exact resume of a real (tiny) run, the NaN stop, the command line's exit
status 2 before anything is written, the batches and the config's flags."""

import dataclasses
import json

import numpy as np
import pytest

from tiny_runs import save_tiny_sand_run
from train import disparity
from train.disparity_config import ConfigError, DisparityConfig, parse_args, validate

# On tiny inputs compiling dominates: XLA:CPU's cheaper backend passes (the steps are the same).
FAST_COMPILE = (("xla_backend_optimization_level", 0), ("xla_llvm_disable_expensive_passes", True))
TINY = DisparityConfig(n_dims=4, crop_hw=(32, 64), max_disparity=16, width=2, conv_impl="lax", steps=2, finetune_after=2,
                       log_every=1, checkpoint_every=100, eval_pairs=0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """TINY starting from a saved 4-D SAND branch (tiny_runs.save_tiny_sand_run)."""
    run = save_tiny_sand_run(tmp_path_factory.mktemp("sand") / "run")
    return dataclasses.replace(TINY, features=str(run))


class FlatSource:
    """Two-plane scenes in closed form: left = texture, right = texture shifted by 4 px."""

    def __init__(self, nan_at: int | None = None):
        self.nan_at = nan_at

    def get(self, seed, index):
        rng = np.random.default_rng([seed, index])
        tex = rng.uniform(size=(32, 80, 3)).astype(np.float32)
        left, right = tex[:, 8:72], tex[:, 12:76]  # right(x) = left(x + 4): disparity 4
        if index == self.nan_at:
            left = np.full_like(left, np.nan)
        return {"left": left, "right": right, "disparity": np.full((32, 64), 4.0, np.float32),
                "labels": np.full((32, 64), 255, np.int32)}


def _run(config, tmp_path, name, **kwargs):
    return disparity.train_and_evaluate(config, tmp_path / name, log=lambda s: None, source=FlatSource(),
                                        compiler_options=FAST_COMPILE, **kwargs)


def test_interrupted_run_resumes_exactly(tiny, tmp_path):
    import jax

    from sand_jax import checkpoint, heads

    # The uninterrupted reference: the run's own compiled step twice from its initial state,
    # on the run's batches (no checkpoint in between).
    init_key, head_key = jax.random.split(jax.random.key(tiny.seed))
    branch = disparity.load_features(tiny, init_key)
    sand_variables, sizes, l2 = branch.variables, branch.group_sizes, branch.l2_normalize
    init_state, frozen_step, _ = disparity.make_steps(tiny, sizes, l2, FAST_COMPILE)
    state = jax.device_put(init_state(head_key, sand_variables), jax.devices()[0])
    for step in range(2):
        batch = disparity.make_batch(FlatSource(), tiny, step)
        state, metrics = frozen_step(state, {k: batch[k] for k in ("left", "right", "disparity", "valid", "labels")})
    reference = jax.device_get(state["head"])
    assert np.isfinite(float(metrics["loss"]))

    _run(tiny, tmp_path, "cut", stop_after=1)
    assert sorted(p.name for p in (tmp_path / "cut" / "checkpoints").glob("[0-9]*")) == ["1"]
    with (tmp_path / "cut" / disparity.METRICS_FILE).open("a") as f:  # killed after logging step 2 (D3)
        f.write(json.dumps({"step": 2, "loss": 1.0}) + '\n{"step": 2, "lo')
    resumed = _run(tiny, tmp_path, "cut")
    assert resumed["step"] == 2 and np.isfinite(resumed["metrics"]["loss"])
    b = heads.load_run(tmp_path / "cut")
    assert b.config["step"] == 2
    for x, y in zip(jax.tree.leaves(reference), jax.tree.leaves(b.head), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    lines = [json.loads(x) for x in (tmp_path / "cut" / disparity.METRICS_FILE).read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2] and lines[0]["phase"] == "frozen"
    # The run's SAND branch reads like any training run's (frozen: unchanged from its start).
    start, _ = checkpoint.load(tiny.features)
    assert b.config["task"] == "disparity" and b.config["n_dims"] == 4
    for x, y in zip(jax.tree.leaves(b.model.variables), jax.tree.leaves(start), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_nan_loss_stops_without_saving(tiny, tmp_path):
    with pytest.raises(disparity.TrainingError, match="non-finite loss .* step 1; stopped without saving"):
        disparity.train_and_evaluate(tiny, tmp_path / "nan", log=lambda s: None, source=FlatSource(nan_at=1),
                                     compiler_options=FAST_COMPILE)
    assert not list((tmp_path / "nan" / "checkpoints").glob("[0-9]*"))  # nothing of the bad step was saved


@pytest.mark.parametrize("flags,match", [
    (["--task", "depth"], "task"),
    (["--data", "disparity"], "data-root"),
    (["--task", "segmentation", "--data", "disparity", "--data-root", "x"], "segmentation"),
    (["--crop-hw", "60,128"], "crop-hw"),
    (["--max-disparity", "24"], "max-disparity"),
    (["--task", "segmentation", "--distance-prior", "true"], "distance-prior"),
    (["--max-disparity", "128"], "crop width"),
    (["--data-disparity", "48"], "data-disparity"),
    (["--disparity-levels", "nearest"], "disparity-levels"),
    (["--data", "disparity", "--data-root", "x", "--data-disparity", "16"], "rendered only"),
    (["--finetune-after", "5000"], "finetune-after"),
    (["--features", "/no/such/run"], "features"),
    (["--data", "disparity", "--data-root", "/no/such/root"], "missing data root"),
])
def test_bad_settings_exit_2_before_writing(tmp_path, capsys, flags, match):
    workdir = tmp_path / "run"
    assert disparity.main([*flags, "--workdir", str(workdir)]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert not workdir.exists()


def test_the_workdir_of_a_posenet_run_is_never_adopted(tiny, tmp_path, capsys):
    """Issue 29 X1: a PoseNet run stopped before its first checkpoint (only config.json), in
    today's format (with its kind) or a config.json without a kind: refused, left as it was."""
    from train import posenet
    from train.posenet_config import PoseNetConfig

    flags = ["--features", tiny.features, "--crop-hw", "32,64", "--max-disparity", "16", "--width", "2"]
    posenet.prepare_workdir(PoseNetConfig(), tmp_path / "new")
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(PoseNetConfig().to_json()))
    for name, match in [("new", "holds a train.posenet run, not a train.disparity run"),
                        ("old", "names no run kind")]:
        before = sorted((tmp_path / name).iterdir())
        assert disparity.main([*flags, "--workdir", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1
        assert sorted((tmp_path / name).iterdir()) == before


def test_a_different_config_in_the_workdir_is_refused(tmp_path, capsys):
    workdir = tmp_path / "run"
    disparity.prepare_workdir(TINY, workdir)
    with pytest.raises(ConfigError, match="differs in: width"):
        disparity.prepare_workdir(dataclasses.replace(TINY, width=3), workdir)
    assert disparity.prepare_workdir(TINY, workdir) is True  # the same config resumes


def test_every_field_is_a_flag_and_round_trips():
    config, workdir = parse_args(["--crop-hw", "48,96", "--skip", "false", "--feature-lr-scale", "0.05",
                                  "--task", "segmentation", "--workdir", "w"])
    assert config.crop_hw == (48, 96) and config.skip is False and config.feature_lr_scale == 0.05 and workdir == "w"
    for f in dataclasses.fields(DisparityConfig):
        assert f.metadata["section"] in ("model", "optim", "data", "run")
    from train.disparity_config import from_json

    assert from_json(json.loads(json.dumps(config.to_json()))) == config
    validate(DisparityConfig())  # the defaults are valid
    # The compiled steps depend on the model and optim sections and the crop only.
    assert disparity.step_key(dataclasses.replace(TINY, seed=5, log_every=3)) == disparity.step_key(TINY)
    assert disparity.step_key(dataclasses.replace(TINY, steps=7, finetune_after=3)) == disparity.step_key(TINY)
    assert disparity.step_key(dataclasses.replace(TINY, features="other/run")) == disparity.step_key(TINY)
    assert disparity.step_key(dataclasses.replace(TINY, width=3)) != disparity.step_key(TINY)


def test_rendered_pairs_are_drawn_for_the_data_range_below_d():
    from sand_jax.data.rendered_stereo import RenderedStereo

    config = DisparityConfig(crop_hw=(32, 64), max_disparity=48, data_disparity=16)
    got = disparity.RenderedPairs(config).get(0, 1)["disparity"]
    want = RenderedStereo(image_hw=(32, 64), max_disparity=16, strength=config.augment).get(0, 1).disparity
    np.testing.assert_array_equal(got, want)
    # The baseline puts the 2nd-percentile depth at 50-95 % of the data range, far below D = 48.
    assert np.percentile(got[np.isfinite(got)], 98) <= 0.95 * 16 + 1e-3


def test_batches_mask_psmnet_valid_pixels():
    class Source:
        def get(self, seed, index):
            d = np.array([[0.0, 3.0, 15.9, 16.0], [np.inf, np.nan, 1.0, 2.0]], np.float32)
            return {"left": np.zeros((2, 4, 3)), "right": np.zeros((2, 4, 3)), "disparity": d + index,
                    "labels": np.zeros((2, 4), np.int32)}

    config = dataclasses.replace(TINY, batch_size=2)
    batch = disparity.make_batch(Source(), config, 3)  # records 6 and 7
    np.testing.assert_array_equal(batch["valid"][0], [[True, True, False, False], [False, False, True, True]])
    np.testing.assert_array_equal(batch["valid"][1], [[True, True, False, False], [False, False, True, True]])
    np.testing.assert_allclose(batch["disparity"][0, 0, :2], [6.0, 9.0])
    assert np.isfinite(batch["disparity"]).all()


def test_eval_disparity_refuses_bad_runs(tiny, tmp_path, capsys):
    from eval import disparity as eval_disparity

    assert eval_disparity.main([str(tmp_path / "none")]) == 2
    assert "no such run" in capsys.readouterr().err
    assert eval_disparity.main([tiny.features]) == 2  # a SAND network run, not a head run
    err = capsys.readouterr().err
    assert "not a disparity or segmentation head run" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def finetuned(tiny, tmp_path_factory):
    """TINY with its second step fine-tuning the SAND branch (one frozen step, one fine-tuning;
    the frozen step is the compiled one of the resume test: the loop's length is not in the key)."""
    config = dataclasses.replace(tiny, steps=2, finetune_after=1)
    workdir = tmp_path_factory.mktemp("ft") / "run"
    result = disparity.train_and_evaluate(config, workdir, log=lambda s: None, source=FlatSource(),
                                          compiler_options=FAST_COMPILE)
    return config, workdir, result


def test_the_finetuning_step_trains_the_sand_branch(finetuned):
    import jax

    from sand_jax import checkpoint, heads

    config, workdir, result = finetuned
    assert result["step"] == 2 and np.isfinite(result["metrics"]["loss"])
    lines = [json.loads(x) for x in (workdir / disparity.METRICS_FILE).read_text().splitlines()]
    assert [x["phase"] for x in lines] == ["frozen", "finetune"]
    run = heads.load_run(workdir)
    start, _ = checkpoint.load(config.features)
    moved = [not np.array_equal(np.asarray(x), np.asarray(y))
             for x, y in zip(jax.tree.leaves(run.model.variables["params"]), jax.tree.leaves(start["params"]), strict=True)]
    # One fine-tuning step moves the branch's weights (only those that got a gradient), all finite.
    assert sum(moved) > len(moved) // 2
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(run.model.variables))


def test_eval_disparity_end_to_end_writes_scores_and_pictures(finetuned, tmp_path):
    from eval import disparity as eval_disparity

    _, workdir, _ = finetuned
    out = tmp_path / "out"
    # Middlebury only (the rendered pairs go through the same predict and scores).
    assert eval_disparity.main([f"tiny={workdir}", "--scale", "0.2", "--max-disparity", "16",
                                "--rendered-pairs", "0", "--out", str(out)]) == 0
    results = json.loads((out / "disparity.json").read_text())
    methods = results["middlebury"]["methods"]
    assert set(methods) == {"tiny: hourglass", "tiny: WTA", "StereoBM", "StereoSGBM",
                            "StereoBM, filled", "StereoSGBM, filled"}
    for name in ("StereoBM", "StereoSGBM"):  # filling leaves the predicted pixels' bad rates alone
        raw, filled = methods[name]["all"], methods[f"{name}, filled"]["all"]
        assert filled["density"] >= raw["density"] and filled["bad_3"] <= raw["bad_3"]
    for scores in methods.values():
        s = scores["all"]
        assert 0 <= s["bad_3"] <= s["bad_2"] <= s["bad_1"] <= 100 and s["epe"] >= 0
    assert (out / "disparity.md").exists() and (out / "middlebury_tiny_hourglass.png").exists()


# ------------------------------------------------ issue 29 D1/D2: data checked before the first write


def _kitti_pair(root, stem="000000_10", *, left_hw=(32, 64), right_hw=(32, 64), disparity=None, ext=".pfm"):
    """One pair of a KITTI-layout folder: textured images and a disparity map (default 4 px)."""
    from sand_jax.data import formats

    rng = np.random.default_rng(len(stem))
    formats.write_image(root / "image_2" / f"{stem}.png", rng.uniform(size=(*left_hw, 3)))
    formats.write_image(root / "image_3" / f"{stem}.png", rng.uniform(size=(*right_hw, 3)))
    d = np.full(left_hw, 4.0, np.float32) if disparity is None else disparity
    (root / "disp_occ_0").mkdir(parents=True, exist_ok=True)
    if ext == ".png":
        formats.write_kitti_disparity(root / "disp_occ_0" / f"{stem}.png", d)
    else:
        formats.write_pfm(root / "disp_occ_0" / f"{stem}.pfm", d)
    return root / "disp_occ_0" / f"{stem}{ext}"


def _eight_bit_png(root):
    import cv2

    path = _kitti_pair(root, ext=".png")
    cv2.imwrite(str(path), np.full((32, 64), 4, np.uint8))


def _truncated_pfm(root):
    path = _kitti_pair(root)
    path.write_bytes(path.read_bytes()[:-100])


def _empty_left_image(root):
    _kitti_pair(root)
    (root / "image_2" / "000000_10.png").write_bytes(b"")


BAD_DATA = {
    "sizes differ": (lambda root: _kitti_pair(root, right_hw=(32, 72)), "must agree"),
    "8-bit PNG": (_eight_bit_png, "single-channel uint16"),
    "below the crop": (lambda root: _kitti_pair(root, left_hw=(16, 64), right_hw=(16, 64)), "at least the crop"),
    "0-byte image": (_empty_left_image, "could not decode"),
    "3-channel PFM": (lambda root: _kitti_pair(root, disparity=np.full((32, 64, 3), 4.0, np.float32)), "one channel"),
    "truncated PFM": (_truncated_pfm, "truncated PFM"),
    # D2: no valid disparity pixel (0 < d < D = 16) anywhere.
    "all 0": (lambda root: _kitti_pair(root, ext=".png", disparity=np.zeros((32, 64), np.float32)), "no valid disparity"),
    "all NaN": (lambda root: _kitti_pair(root, disparity=np.full((32, 64), np.nan, np.float32)), "no valid disparity"),
    "negative": (lambda root: _kitti_pair(root, disparity=np.full((32, 64), -3.0, np.float32)), "no valid disparity"),
    "all >= D": (lambda root: _kitti_pair(root, disparity=np.full((32, 64), 16.0, np.float32)), "no valid disparity"),
}


@pytest.mark.parametrize("case", sorted(BAD_DATA))
def test_unusable_kitti_data_is_refused_in_one_line_before_writing(case, tmp_path, capsys):
    make, match = BAD_DATA[case]
    make(tmp_path / "data")
    workdir = tmp_path / "run"
    code = disparity.main(["--data", "disparity", "--data-root", str(tmp_path / "data"), "--crop-hw", "32,64",
                           "--max-disparity", "16", "--features", "/not/loaded/first", "--workdir", str(workdir)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: data (disparity): no usable pair") and match in err, err
    assert len(err.strip().splitlines()) == 1 and not workdir.exists()


def test_a_corrupt_pair_mid_run_is_skipped_and_counted(tiny, tmp_path):
    """Pair 1 of two is a 0-byte image: its records are replaced by readable ones (counted in
    metrics.jsonl), and the run finishes."""
    root = tmp_path / "data"
    _kitti_pair(root, "000000_10")
    _kitti_pair(root, "000001_10")
    (root / "image_2" / "000001_10.png").write_bytes(b"")
    config = dataclasses.replace(tiny, data="disparity", data_root=str(root), steps=2, finetune_after=2)
    log = []
    result = disparity.train_and_evaluate(config, tmp_path / "run", log=log.append, compiler_options=FAST_COMPILE)
    assert result["step"] == 2 and np.isfinite(result["metrics"]["loss"])
    lines = [json.loads(x) for x in (tmp_path / "run" / disparity.METRICS_FILE).read_text().splitlines()]
    assert lines[0]["skipped_corrupt"] == 0 and lines[-1]["skipped_corrupt"] >= 1  # record 1 reads pair 1
    assert any("skipped a record" in s and "000001_10.png" in s for s in log)
