"""PoseNet (paper section 5.3): the loss and rotation error on hand-computed cases, quaternions
against hand-written matrices and SciPy, the regressor's shapes and ResNet34's parameter count,
the Cambridge Landmarks reader and its one-line errors, the rendered-scene writer, and tiny real
runs of train.posenet (one step, exact resume, the NaN stop, exit 2 before writing) and of
eval.posenet on them."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sand_jax.data import cambridge
from sand_jax.data.record import DataError
from sand_jax.heads import posenet
from tiny_runs import save_tiny_sand_run
from train import posenet as train_posenet
from train.posenet_config import PoseNetConfig

# On tiny inputs compiling dominates: XLA:CPU's cheaper backend passes (the steps are the same).
FAST_COMPILE = (("xla_backend_optimization_level", 0), ("xla_llvm_disable_expensive_passes", True))
HW = (32, 48)
TINY = PoseNetConfig(features="none", blocks=(1,), width=4, image_hw=HW, steps=2, batch_size=2, n_train=2, n_test=1,
                     log_every=1, checkpoint_every=100)
S45 = math.sqrt(0.5)


# ----------------------------------------------------------------------- loss and metrics


def test_pose_loss_hand_case():
    # Row 0: position error |(3, 4, 0)| = 5; q_hat (0, 0, 0, 3) normalises to (0, 0, 0, 1), at
    # distance sqrt(2) from (1, 0, 0, 0) (and sqrt(2) from its negation). Row 1: exact position;
    # q_hat = -2 q is the same rotation: orientation term 0 (the plain ||q - n|| would be 2).
    x_hat = jnp.array([[3.0, 4.0, 0.0], [1.0, 2.0, 3.0]])
    x = jnp.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    q_hat = jnp.array([[0.0, 0.0, 0.0, 3.0], [-2.0, 0.0, 0.0, 0.0]])
    q = jnp.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    loss, terms = jax.jit(lambda *a: posenet.pose_loss(*a, beta=10.0))(x_hat, q_hat, x, q)
    np.testing.assert_allclose(float(terms["position"]), 2.5, rtol=1e-6)
    np.testing.assert_allclose(float(terms["orientation"]), math.sqrt(2) / 2, rtol=1e-6)
    np.testing.assert_allclose(float(loss), (5 + 10 * math.sqrt(2)) / 2, rtol=1e-6)
    # An orientation half-way: q_hat = (1, 0, 0, 1) -> (s, 0, 0, s); |(1 - s, 0, 0, -s)|.
    _, t = posenet.pose_loss(x[:1], jnp.array([[1.0, 0, 0, 1.0]]), x[:1], q[:1], beta=1.0)
    np.testing.assert_allclose(float(t["orientation"]), math.sqrt((1 - S45) ** 2 + 0.5), rtol=1e-6)
    with pytest.raises(ValueError, match="quaternions must both be"):
        posenet.pose_loss(x, q_hat[:1], x, q, beta=1.0)


def test_rotation_error_hand_cases():
    identity = [1.0, 0.0, 0.0, 0.0]
    z90, z120 = [S45, 0, 0, S45], [math.cos(math.pi / 3), 0, 0, math.sin(math.pi / 3)]
    tiny = [math.cos(0.5e-6), 0, math.sin(0.5e-6), 0]  # 1e-6 rad about y: acos would round it to 0
    q_hat = np.array([z90, [-S45, 0, 0, -S45], z120, [0.0, 2.0, 0, 0], tiny])
    q = np.array([identity, identity, z90, identity, identity])
    np.testing.assert_allclose(posenet.rotation_error_deg(q_hat, q), [90, 90, 30, 180, math.degrees(1e-6)], rtol=1e-9)
    np.testing.assert_allclose(posenet.position_error(np.array([[1.0, 2, 2]]), np.zeros((1, 3))), [3.0])
    with pytest.raises(ValueError, match="zero"):
        posenet.rotation_error_deg(np.zeros((1, 4)), np.array([identity]))


def test_quaternions_against_hand_matrices_and_scipy():
    z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(cambridge.rotation_to_quaternion(z90), [S45, 0, 0, S45], atol=1e-12)
    np.testing.assert_allclose(cambridge.rotation_to_quaternion(np.diag([1.0, -1, -1])), [0, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(cambridge.quaternion_to_rotation(np.array([S45, 0, 0, S45])), z90, atol=1e-12)
    rots = Rotation.random(50, random_state=0)
    for r, xyzw in zip(rots.as_matrix(), rots.as_quat()):
        want = np.roll(xyzw, 1) * (1 if xyzw[3] >= 0 else -1)  # SciPy is (x, y, z, w)
        np.testing.assert_allclose(cambridge.rotation_to_quaternion(r), want, atol=1e-9)
        np.testing.assert_allclose(cambridge.quaternion_to_rotation(want), r, atol=1e-9)
    with pytest.raises(ValueError, match="rotation"):
        cambridge.rotation_to_quaternion(np.diag([1.0, 1, -1]))


def test_regressor_shapes_and_resnet34_size():
    net = posenet.PoseNet(blocks=(1, 1), width=4)
    x = jnp.ones((2, *HW, 5))
    variables = jax.jit(net.init, compiler_options=dict(FAST_COMPILE))(jax.random.key(0), x)
    out = jax.jit(net.apply, compiler_options=dict(FAST_COMPILE))(variables, x)
    assert out.shape == (2, posenet.OUTPUTS)
    ref_x, ref_q = jnp.array([1.0, 2, 3]), jnp.array([0.0, 1, 0, 0])
    positions, quaternions = posenet.split_output(out, ref_x, ref_q)
    # The last layer starts at zero: the first prediction is the reference pose.
    assert positions.shape == (2, 3) and quaternions.shape == (2, 4)
    np.testing.assert_array_equal(np.asarray(positions), np.tile(ref_x, (2, 1)))
    # torchvision's resnet34 has 21,797,672 parameters with its 1000-way fc (513,000 of them);
    # ours replaces it by a 7-way one (512 * 7 + 7).
    shapes = jax.eval_shape(lambda: posenet.PoseNet(posenet.RESNET34, 64).init(jax.random.key(0), jnp.zeros((1, 64, 64, 3))))
    assert sum(math.prod(a.shape) for a in jax.tree.leaves(shapes["params"])) == 21_797_672 - 513_000 + 512 * 7 + 7
    with pytest.raises(ValueError, match=r"\(B, H, W, C\)"):
        jax.eval_shape(net.apply, variables, x[0])


def _stem_moments(head, inputs):
    """Mean and variance over all ``inputs`` of the regressor's stem convolution (the input of
    its first batch norm), by lax.conv (not the module)."""
    kernel = np.asarray(head["params"]["Conv_0"]["kernel"])
    y = np.asarray(jax.lax.conv_general_dilated(jnp.asarray(inputs), jnp.asarray(kernel), (2, 2), ((3, 3), (3, 3)),
                                                dimension_numbers=("NHWC", "HWIO", "NHWC")), np.float64)
    return y.mean((0, 1, 2)), y.var((0, 1, 2))


def test_recompute_batch_stats_are_the_population_moments():
    net = posenet.PoseNet(blocks=(1,), width=4)
    x = np.random.default_rng(0).standard_normal((5, 16, 16, 3)).astype(np.float32)
    head = jax.jit(net.init, compiler_options=dict(FAST_COMPILE))(jax.random.key(0), x[:1])
    order = np.array([4, 0, 3, 1, 2])  # batches (4, 0) and (3, 1); image 2, the remainder, left out
    new = posenet.recompute_batch_stats(head, x, blocks=(1,), width=4, batch_size=2, order=order)
    mean, var = _stem_moments(head, x[[4, 0, 3, 1]])
    np.testing.assert_allclose(np.asarray(new["batch_stats"]["BatchNorm_0"]["mean"]), mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(new["batch_stats"]["BatchNorm_0"]["var"]), var, rtol=1e-4, atol=1e-6)
    assert not np.allclose(var, _stem_moments(head, x)[1], rtol=1e-3)  # image 2 would change them
    # Deeper layers change too; the parameters do not.
    block = new["batch_stats"]["BasicBlock_0"]["BatchNorm_0"]["var"]
    assert not np.allclose(np.asarray(block), np.asarray(head["batch_stats"]["BasicBlock_0"]["BatchNorm_0"]["var"]))
    for a, b in zip(jax.tree.leaves(new["params"]), jax.tree.leaves(head["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="permutation"):
        posenet.recompute_batch_stats(head, x, blocks=(1,), width=4, batch_size=2, order=np.zeros(5, int))


# ------------------------------------------------------------------------------ the data


def _write_layout(root, rows, n_images=2):
    from sand_jax.data import formats

    (root / "seq1").mkdir(parents=True, exist_ok=True)
    for i in range(n_images):
        formats.write_image(root / "seq1" / f"frame{i}.png", np.full((8, 12, 3), 40 * i, np.uint8))
    path = root / "dataset_train.txt"
    path.write_text("\n".join(list(cambridge.HEADER) + rows) + "\n\n")
    return path


def test_reader_reads_and_normalises(tmp_path):
    _write_layout(tmp_path, ["seq1/frame0.png 1 2 3 1.004 0 0 0", "seq1/frame1.png -1.5 0 2e1 0 0.6 0 0.8"])
    split = cambridge.read_split(tmp_path, "train")
    assert split.names == ("seq1/frame0.png", "seq1/frame1.png") and split.images.shape == (2, 8, 12, 3)
    np.testing.assert_allclose(split.positions, [[1, 2, 3], [-1.5, 0, 20]])
    np.testing.assert_allclose(split.quaternions, [[1, 0, 0, 0], [0, 0.6, 0, 0.8]])  # 1.004 normalised
    assert split.images[1].max() == 40
    assert cambridge.read_split(tmp_path, "train", image_hw=(4, 6)).images.shape == (2, 4, 6, 3)


@pytest.mark.parametrize("row,match", [
    ("seq1/missing.png 1 2 3 1 0 0 0", "missing.png does not exist"),
    ("seq1/frame0.png 1 2 3 1 0 0", "expected 8 fields .* got 7"),
    ("seq1/frame0.png 1 2 3 0 0 0 0", "quaternion is zero"),
    ("seq1/frame0.png 1 2 3 2 0 0 0", "norm 2, not 1"),
    ("seq1/frame0.png 1 nan 3 1 0 0 0", "non-finite"),
    ("seq1/frame0.png 1 x 3 1 0 0 0", "must be numbers"),
    ("seq1/frame0.png 1e300 1e300 1e300 1 0 0 0", "beyond 1e\\+06 m of the origin"),  # issue 29 P3
    ("seq1/frame0.png 1 2 3e7 1 0 0 0", "not a plausible camera centre"),
])
def test_reader_errors_name_the_file_and_line(tmp_path, row, match):
    path = _write_layout(tmp_path, ["seq1/frame1.png 0 0 0 1 0 0 0", row])
    with pytest.raises(DataError, match=match) as e:
        cambridge.read_split(tmp_path, "train")
    assert str(e.value).startswith(f"{path}:5: ") and "\n" not in str(e.value)


def test_split_files_without_header_lines_lose_no_image(tmp_path):
    """Issue 29 P2: the header lines are recognised, not skipped by count."""
    rows = ["seq1/frame0.png 1 2 3 1 0 0 0", "seq1/frame1.png 4 5 6 1 0 0 0"]
    path = _write_layout(tmp_path, rows)
    for lines in (rows, [cambridge.HEADER[0], *rows], list(cambridge.HEADER) + rows):
        path.write_text("\n".join(lines) + "\n")
        split = cambridge.read_split(tmp_path, "train")
        assert split.names == ("seq1/frame0.png", "seq1/frame1.png")
        np.testing.assert_allclose(split.positions, [[1, 2, 3], [4, 5, 6]])
    path.write_text("\n".join(["seq1/frame0.png 1 2 3 1 0 0", *rows]) + "\n")  # a broken first row is no header
    with pytest.raises(DataError, match=f"{path}:1: expected 8 fields"):
        cambridge.read_split(tmp_path, "train")


def test_rendered_scene_writes_and_reads_back(tmp_path):
    splits = cambridge.render_scene(3, image_hw=(16, 24), n_train=2, n_test=1)
    assert splits["train"].images.shape == (2, 16, 24, 3) and splits["test"].names == ("seq2/frame00001.png",)
    assert splits["train"].images.std() > 5  # textured, not blank
    np.testing.assert_allclose(np.linalg.norm(splits["train"].quaternions, axis=1), 1, atol=1e-12)
    cambridge.write_scene(tmp_path, splits)
    for name in ("train", "test"):
        back = cambridge.read_split(tmp_path, name)
        assert back.names == splits[name].names
        np.testing.assert_array_equal(back.images, splits[name].images)
        np.testing.assert_allclose(back.positions, splits[name].positions, atol=1e-8)
        np.testing.assert_allclose(back.quaternions, splits[name].quaternions, atol=1e-8)
    with pytest.raises(DataError, match="refusing to overwrite"):
        cambridge.write_scene(tmp_path, splits)


def test_pose_loss_gradient_is_finite_at_an_exact_prediction():
    """Issue 29 P1: the norm's gradient at 0 is 0, not 0 / 0."""
    x = jnp.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    q = jnp.array([[1.0, 0.0, 0.0, 0.0], [S45, 0.0, S45, 0.0]])
    grads = jax.grad(lambda xh, qh: posenet.pose_loss(xh, qh, x, q, beta=10.0)[0], argnums=(0, 1))(x, q)
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_array_equal(np.asarray(grads[0]), 0.0)
    # Values unchanged, and NaN still propagates (a NaN pose must stop a run, not vanish).
    assert float(posenet.safe_norm(jnp.array([3.0, 4.0]))) == 5.0
    assert np.isnan(float(posenet.safe_norm(jnp.array([np.nan, 0.0]))))


# ------------------------------------------------------------------------------ training


def synthetic_splits(n_train=6, n_test=3, nan_position=False, hw=HW, fixed_centre=False):
    """Views whose brightness pattern encodes the pose: enough for real (if tiny) learning.
    ``fixed_centre``: every camera at one position (a rotation-only scene)."""
    rng = np.random.default_rng(0)

    def split(n, prefix):
        positions = np.full((n, 3), 0.25) if fixed_centre else rng.uniform(-1, 1, (n, 3))
        quaternions = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_quat()[:, [3, 0, 1, 2]]
        ramp = np.linspace(0, 1, hw[1])[None, :, None]
        images = np.clip(0.5 + 0.4 * positions[:, None, None, :] * ramp + 0.05 * rng.standard_normal((n, *hw, 3)), 0, 1)
        if nan_position:
            positions[:] = np.nan
        return cambridge.PoseSplit(tuple(f"{prefix}/{i}.png" for i in range(n)), np.round(images * 255).astype(np.uint8),
                                   positions, quaternions)

    return {"train": split(n_train, "seq1"), "test": split(n_test, "seq2")}


def _run(config, path, **kwargs):
    kwargs.setdefault("data", synthetic_splits())
    return train_posenet.train_and_evaluate(config, path, log=lambda s: None, compiler_options=FAST_COMPILE, **kwargs)


def _head_leaves(run_dir):
    run = posenet.load_run(run_dir)
    return run.config["step"], [np.asarray(x) for x in jax.tree.leaves((run.head, run.reference))]


@pytest.fixture(scope="module")
def raw_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("posenet") / "raw"
    return path, _run(TINY, path)


def test_one_step_trains_and_scores(raw_run):
    path, result = raw_run
    assert result["step"] == 2 and np.isfinite(result["metrics"]["loss"]) and result["metrics"]["grad_norm"] > 0
    summary = json.loads((path / "evaluation.json").read_text())["summary"]
    assert summary["test_images"] == 3 and summary["median_position_m"] > 0 and 0 <= summary["median_rotation_deg"] <= 180
    run = posenet.load_run(path)
    assert run.model is None and run.config["kind"] == "posenet" and run.config["step"] == 2
    # The stored reference pose is the training split's mean position.
    np.testing.assert_allclose(np.asarray(run.reference["position"]), synthetic_splits()["train"].positions.mean(0), rtol=1e-6)


def test_interrupted_run_resumes_exactly(raw_run, tmp_path):
    full_path, _ = raw_run
    _run(TINY, tmp_path / "cut", stop_after=1)
    assert _head_leaves(tmp_path / "cut")[0] == 1
    with (tmp_path / "cut" / train_posenet.METRICS_FILE).open("a") as f:  # killed after logging step 2 (D3)
        f.write(json.dumps({"step": 2, "loss": 1.0}) + '\n{"step": 2, "lo')
    assert _run(TINY, tmp_path / "cut")["step"] == 2
    (s1, a), (s2, b) = _head_leaves(full_path), _head_leaves(tmp_path / "cut")
    assert s1 == s2 == 2 and len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    lines = [json.loads(x) for x in (tmp_path / "cut" / train_posenet.METRICS_FILE).read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2]


def test_nan_loss_stops_without_saving(tmp_path):
    with pytest.raises(train_posenet.TrainingError, match="non-finite loss .* step 0; stopped without saving"):
        _run(TINY, tmp_path / "nan", data=synthetic_splits(nan_position=True))
    assert not list((tmp_path / "nan" / "checkpoints").glob("[0-9]*"))


@pytest.mark.parametrize("data,batch_size", [(synthetic_splits(fixed_centre=True), 2),
                                              (synthetic_splits(n_train=1, n_test=1), 1)])
def test_a_rotation_only_scene_or_a_one_image_split_trains(data, batch_size, tmp_path):
    """Issue 29 P1: every prediction starts exact there (the reference pose); the loss's
    gradient must not be NaN."""
    result = _run(dataclasses.replace(TINY, batch_size=batch_size), tmp_path / "run", data=data)
    assert result["step"] == 2 and np.isfinite(result["metrics"]["loss"]) and result["evaluation"] is not None


def test_a_split_smaller_than_the_batch_is_refused_in_one_line(tmp_path):
    with pytest.raises(train_posenet.ConfigError, match="batch-size: the training split has 1 images"):
        _run(TINY, tmp_path / "run", data=synthetic_splits(n_train=1, n_test=1))
    assert not (tmp_path / "run").exists()


def test_the_batch_size_is_not_bounded_by_the_rendered_scene_with_a_data_root():
    """Issue 29 P5: --n-train sizes the rendered scene only."""
    from train.posenet_config import ConfigError, parse_args

    config, _ = parse_args(["--data-root", "scene", "--batch-size", "256"])
    assert config.batch_size == 256
    with pytest.raises(ConfigError, match="n-train"):
        parse_args(["--batch-size", "256"])


@pytest.mark.parametrize("flags,match", [
    (["--features", "random:0"], "features"),
    (["--features", "none", "--finetune"], "finetune"),
    (["--blocks", "1,0"], "blocks"),
    (["--image-hw", "8,8"], "image-hw"),
    (["--beta", "-1"], "beta"),
    (["--features", "/no/such/run"], "features"),
    (["--features", "none", "--data-root", "/no/such/scene"], "/no/such/scene"),
])
def test_bad_settings_exit_2_before_writing(tmp_path, capsys, flags, match):
    workdir = tmp_path / "run"
    assert train_posenet.main([*flags, "--workdir", str(workdir)]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert not workdir.exists()


def test_eval_writes_table_json_and_png(raw_run, tmp_path, capsys):
    from eval import posenet as eval_posenet

    path, _ = raw_run
    out = tmp_path / "out"
    data_root = tmp_path / "scene"
    cambridge.write_scene(data_root, synthetic_splits())
    assert eval_posenet.main([f"raw={path}", "--data-root", str(data_root), "--out", str(out)]) == 0
    results = json.loads((out / "posenet.json").read_text())
    row = results["runs"][0]
    assert row["label"] == "raw" and row["features"] == "none" and row["test_images"] == 3
    # The errors recomputed here from the saved predictions (NumPy, not the library's metrics).
    pred, true = np.array(row["predicted_positions"]), synthetic_splits()["test"].positions
    np.testing.assert_allclose(row["median_position_m"], np.median(np.sqrt(((pred - true) ** 2).sum(1))), rtol=1e-6)
    assert (out / "posenet.md").read_text().count("|") > 10 and (out / "posenet_positions.png").stat().st_size > 1000
    assert eval_posenet.main(["/no/such/run"]) == 2
    assert "no such run" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_sand(tmp_path_factory):
    """A saved 4-D SAND branch (tiny_runs.save_tiny_sand_run)."""
    return save_tiny_sand_run(tmp_path_factory.mktemp("sand") / "run")


# The runs on the SAND branch: the smallest --image-hw (its gradient runs on 116x116 with the
# zero border) and one compiled feature pass (chunks of 2) for all of them.
SAND_HW = (16, 16)
SAND_DATA = dict(n_train=2, n_test=2, hw=SAND_HW)


@pytest.fixture(scope="module")
def frozen_sand_run(tiny_sand, tmp_path_factory):
    """Two frozen steps on the tiny SAND branch's features (the reference of the fine-tuning test)."""
    config = dataclasses.replace(TINY, features=str(tiny_sand), image_hw=SAND_HW)
    path = tmp_path_factory.mktemp("posenet") / "frozen"
    return path, _run(config, path, data=synthetic_splits(**SAND_DATA))


def test_frozen_sand_features_train_the_regressor_only(tiny_sand, frozen_sand_run):
    from sand_jax import checkpoint

    path, result = frozen_sand_run
    assert result["step"] == 2 and np.isfinite(result["metrics"]["loss"]) and result["evaluation"] is not None
    run = posenet.load_run(path)
    assert run.config["n_dims"] == 4 and run.config["features"] == str(tiny_sand)
    start, _ = checkpoint.load(tiny_sand)
    for x, y in zip(jax.tree.leaves(run.model.variables), jax.tree.leaves(start)):  # frozen: the branch as it started
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The regressor's stem reads the 4 SAND channels, not the 3 of the image.
    assert run.head["params"]["Conv_0"]["kernel"].shape[2] == 4


def test_huge_finite_weights_stop_at_the_non_finite_state_guard(tiny_sand, tmp_path, capsys):
    """Issue 29 P4: a finite .pth whose features overflow the regressor's batch-norm variance
    (the loss stays finite): exit 3 in one line, nothing saved (sand_jax.checkpoint.write_step)."""
    torch = pytest.importorskip("torch")
    from sand_jax import checkpoint

    variables, _ = checkpoint.load(tiny_sand)
    state_dict = {}
    for key, collection, path, kind in checkpoint.torch_key_map():
        value = variables[collection]
        for p in path:
            value = value[p]
        value = np.asarray(value, np.float32) * (1e14 if key == "final.weight" else 1.0)
        state_dict[key] = torch.from_numpy(np.ascontiguousarray(value.transpose(3, 2, 0, 1) if kind == "conv" else value))
    torch.save({"model": state_dict}, tmp_path / "huge.pth")
    config = dataclasses.replace(TINY, features=str(tmp_path / "huge.pth"), image_hw=SAND_HW, steps=1)
    from train import rundir

    code = rundir.exit_status(lambda: _run(config, tmp_path / "run", data=synthetic_splits(**SAND_DATA)))
    err = capsys.readouterr().err
    assert code == 3 and len(err.strip().splitlines()) == 1
    assert "non-finite values (NaN or inf) in head/batch_stats/" in err and "stopped without saving it" in err
    assert not list((tmp_path / "run" / "checkpoints").glob("[0-9]*"))


def test_finetuning_step_trains_the_sand_branch(tiny_sand, frozen_sand_run, tmp_path):
    """One frozen step, then one fine-tuning step (--finetune-after 1), against the frozen run
    of the same two steps."""
    from sand_jax import checkpoint

    data = synthetic_splits(**SAND_DATA)
    tuned = dataclasses.replace(TINY, features=str(tiny_sand), image_hw=SAND_HW, finetune=True, finetune_after=1)
    result = _run(tuned, tmp_path / "tuned", data=data)
    assert result["step"] == 2 and result["metrics"]["phase"] == "finetune" and result["evaluation"] is not None
    lines = [json.loads(x) for x in (tmp_path / "tuned" / train_posenet.METRICS_FILE).read_text().splitlines()]
    frozen_lines = [json.loads(x) for x in (frozen_sand_run[0] / train_posenet.METRICS_FILE).read_text().splitlines()]
    assert [x["phase"] for x in lines] == ["frozen", "finetune"]
    # At the switch the SAND branch is still the frozen one: the fine-tuning step's loss (taken
    # before its update) is the frozen step's on the same state and batch.
    np.testing.assert_allclose(lines[1]["loss"], frozen_lines[1]["loss"], rtol=1e-5)
    assert lines[1]["grad_norm"] > frozen_lines[1]["grad_norm"]  # the SAND branch's gradient counts too
    start, _ = checkpoint.load(tiny_sand)
    run = posenet.load_run(tmp_path / "tuned")
    moved = [not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
             zip(jax.tree.leaves(run.model.variables["params"]), jax.tree.leaves(start["params"]))]
    assert sum(moved) > len(moved) // 2  # trained...
    for a, b in zip(jax.tree.leaves(run.model.variables["batch_stats"]), jax.tree.leaves(start["batch_stats"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # ...with inference-mode batch norm
    # The stored regressor's first batch norm holds the moments of the final branch's features
    # over the training split (--recompute-bn), not the running averages of the frozen ones.
    final = train_posenet.inputs_of(run.model.variables, data["train"].images, (4,), False, FAST_COMPILE)
    mean, var = _stem_moments(run.head, final)
    np.testing.assert_allclose(np.asarray(run.head["batch_stats"]["BatchNorm_0"]["mean"]), mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(run.head["batch_stats"]["BatchNorm_0"]["var"]), var, rtol=1e-4, atol=1e-6)
    assert json.loads((tmp_path / "tuned" / "evaluation.json").read_text())["bn_recomputed_relative_change"] > 0
