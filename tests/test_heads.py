"""sand_jax.heads: the cost volume against a NumPy loop, the regression and the losses against
hand-computed / NumPy references, and the hourglass nets' shapes and gradients on tiny inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import heads

H, W, C, D = 32, 64, 3, 16
# On tiny inputs compiling dominates: XLA:CPU's cheaper backend passes halve it.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _numpy_volume(f1, f2, max_disparity, factor, pooling):
    """The volume by explicit loops over pixels and levels (independent of the vectorised one)."""
    b, h, w, c = f1.shape
    hs, ws = h // factor, w // factor

    def reduce(f):
        out = np.zeros((b, hs, ws, c))
        for i in range(hs):
            for j in range(ws):
                block = f[:, i * factor:(i + 1) * factor, j * factor:(j + 1) * factor]
                out[:, i, j] = block.mean(axis=(1, 2)) if pooling == "average" else block[:, 0, 0]
        return out

    g1, g2 = reduce(f1), reduce(f2)
    vol = np.zeros((b, max_disparity // factor, hs, ws, 2 * c))
    for n in range(b):
        for d in range(max_disparity // factor):
            for y in range(hs):
                for x in range(ws):
                    if x - d >= 0:
                        vol[n, d, y, x, :c] = g1[n, y, x]
                        vol[n, d, y, x, c:] = g2[n, y, x - d]
    return vol


@pytest.mark.parametrize("factor,pooling", [(4, "average"), (4, "strided"), (1, "average")])
def test_cost_volume_matches_numpy_loop(factor, pooling):
    rng = np.random.default_rng(0)
    hw = (8, 20) if factor == 1 else (16, 24)
    f1 = rng.standard_normal((2, *hw, C)).astype(np.float32)
    f2 = rng.standard_normal((2, *hw, C)).astype(np.float32)
    max_d = 8
    fn = jax.jit(lambda a, b: heads.cost_volume(a, b, max_d, downsample=factor, pooling=pooling))
    got = np.asarray(fn(f1, f2))
    want = _numpy_volume(f1, f2, max_d, factor, pooling)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=1e-6)
    # Unbatched input gives the first pair's volume.
    np.testing.assert_allclose(np.asarray(heads.cost_volume(f1[0], f2[0], max_d, downsample=factor, pooling=pooling)), want[0], atol=1e-6)


def test_cost_volume_levels_beyond_width_are_zero():
    f = np.ones((1, 4, 8, 2), np.float32)
    vol = np.asarray(heads.cost_volume(f, f, 16, downsample=4))  # 2 x 2 map, 4 levels
    assert vol.shape == (1, 4, 1, 2, 4)
    assert (vol[0, 0] == 1).all() and (vol[0, 1, :, 0] == 0).all() and (vol[0, 1, :, 1] == 1).all()
    assert (vol[0, 2:] == 0).all()


@pytest.mark.parametrize("call,match", [
    (lambda: heads.cost_volume(np.zeros((8, 8, 2)), np.zeros((8, 4, 2)), 4), "equal"),
    (lambda: heads.cost_volume(np.zeros((8, 8, 2)), np.zeros((8, 8, 2)), 6), "multiple"),
    (lambda: heads.cost_volume(np.zeros((6, 8, 2)), np.zeros((6, 8, 2)), 8), "multiples"),
    (lambda: heads.cost_volume(np.zeros((8, 8, 2)), np.zeros((8, 8, 2)), 8, pooling="max"), "pooling"),
    (lambda: heads.check_sizes((32, 40), 16, 4), "multiples"),
])
def test_bad_inputs_raise_one_line(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_disparity_regression_hand_computed():
    # scores (0, log 3) -> p = (1/4, 3/4) -> 0.75; along axis 1 of a (1, 2, 1) map.
    scores = jnp.array([[[0.0], [np.log(3.0)]]])
    np.testing.assert_allclose(np.asarray(heads.disparity_regression(scores, axis=1)), [[0.75]], rtol=1e-6)
    # The soft argmin prefers low cost: costs (log 3, 0) give the same 0.75.
    np.testing.assert_allclose(np.asarray(heads.soft_argmin(-scores, axis=1)), [[0.75]], rtol=1e-6)


def test_soft_argmin_matches_numpy():
    rng = np.random.default_rng(1)
    cost = rng.standard_normal((2, 7, 3, 5)).astype(np.float32) * 3
    e = np.exp(-cost - (-cost).max(axis=1, keepdims=True))
    p = e / e.sum(axis=1, keepdims=True)
    want = (p * np.arange(7)[None, :, None, None]).sum(axis=1)
    np.testing.assert_allclose(np.asarray(jax.jit(heads.soft_argmin)(cost)), want, rtol=1e-5, atol=1e-6)


def test_upsample_volume_matches_numpy_interp():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1, 3, 4, 5))
    out = (6, 7, 9)
    want = x
    for axis, n in zip((1, 2, 3), out):
        coords = np.linspace(0, want.shape[axis] - 1, n)  # align corners
        want = np.apply_along_axis(lambda v: np.interp(coords, np.arange(len(v)), v), axis, want)
    got = np.asarray(heads.upsample_volume(jnp.asarray(x, jnp.float32), out))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_exact_levels_put_level_k_at_shift_k_times_the_step():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 4, 3, 5))
    out = (16, 6, 9)
    # Reference: np.interp at d / 4 along the levels (it clamps past the last level), then
    # align corners along height and width.
    want = np.apply_along_axis(lambda v: np.interp(np.arange(16) / 4, np.arange(4), v), 1, x)
    for axis, n in zip((2, 3), out[1:]):
        coords = np.linspace(0, want.shape[axis] - 1, n)
        want = np.apply_along_axis(lambda v: np.interp(coords, np.arange(len(v)), v), axis, want)
    got = np.asarray(heads.upsample_volume(jnp.asarray(x, jnp.float32), out, "exact"))
    np.testing.assert_allclose(got, want, atol=1e-5)
    # A volume certain of level 3 (shift 12 px): exact regression reads 12 (scores 50 at 12,
    # 25 at 11 and 13); align corners puts level 3 at 3 * 31 / 7 = 13.29 of D = 32 (8 levels),
    # so d = 13 scores 43.5, d = 14 33.9 and d = 12 21.0: the regression reads 13.00.
    peaked = np.full((1, 8, 1, 1), -50.0, np.float32)
    peaked[0, 3] = 50.0
    for levels, want_d in (("exact", 12.0), ("align_corners", 13.0)):
        d = heads.disparity_regression(heads.upsample_volume(jnp.asarray(peaked), (32, 1, 1), levels))
        np.testing.assert_allclose(float(d[0, 0, 0]), want_d, atol=1e-3)
    with pytest.raises(ValueError, match="not one of"):
        heads.upsample_volume(jnp.asarray(x), out, "nearest")
    with pytest.raises(ValueError, match="multiple of"):
        heads.upsample_volume(jnp.asarray(x), (15, 6, 9), "exact")


def test_smooth_l1_with_mask_hand_computed():
    pred = jnp.array([0.0, 1.0, 5.0, 2.0])
    target = jnp.array([0.5, 3.0, 5.0, jnp.nan])  # errors 0.5 (quadratic), 2 (linear), 0, invalid
    valid = jnp.array([True, True, True, False])
    # (0.5 * 0.25 + (2 - 0.5) + 0) / 3
    np.testing.assert_allclose(float(heads.smooth_l1(pred, target, valid)), (0.125 + 1.5) / 3, rtol=1e-6)
    grad = jax.grad(lambda p: heads.smooth_l1(p, target, valid))(pred)
    np.testing.assert_allclose(np.asarray(grad), [-0.5 / 3, -1 / 3, 0.0, 0.0], atol=1e-7)
    assert float(heads.smooth_l1(pred, target, jnp.zeros(4, bool))) == 0.0


def test_disparity_loss_uses_psmnet_weights():
    rng = np.random.default_rng(3)
    preds = rng.uniform(0, 10, (3, 2, 4, 5)).astype(np.float32)
    target = rng.uniform(0, 10, (2, 4, 5)).astype(np.float32)
    valid = rng.uniform(size=(2, 4, 5)) < 0.6

    def huber(p):
        e = np.abs(p - target)[valid]
        return np.where(e < 1, 0.5 * e**2, e - 0.5).mean()

    want = 0.5 * huber(preds[0]) + 0.7 * huber(preds[1]) + 1.0 * huber(preds[2])
    got = float(jax.jit(heads.disparity_loss)(preds, target, valid))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    with pytest.raises(ValueError, match="weight"):
        heads.disparity_loss(preds, target, valid, weights=(1.0, 1.0))


def test_cross_entropy_with_ignore_matches_numpy():
    rng = np.random.default_rng(4)
    logits = rng.standard_normal((3, 4, 5)).astype(np.float32)
    labels = rng.integers(0, 5, (3, 4))
    labels[0, :2] = 255
    labels[2, 3] = 255
    keep = labels != 255
    lse = np.log(np.exp(logits).sum(-1))
    picked = np.take_along_axis(logits, np.where(keep, labels, 0)[..., None], -1)[..., 0]
    want = (lse - picked)[keep].mean()
    np.testing.assert_allclose(float(jax.jit(heads.cross_entropy)(logits, labels)), want, rtol=1e-5)
    assert float(heads.cross_entropy(logits, np.full((3, 4), 255))) == 0.0
    seg = heads.segmentation_loss(np.stack([logits] * 3)[:, None], labels[None])
    np.testing.assert_allclose(float(seg), 2.2 * want, rtol=1e-5)


def test_confusion_and_iou_hand_computed():
    labels = np.array([0, 0, 1, 1, 2, 255])
    pred = np.array([0, 1, 1, 1, 0, 2])
    c = heads.confusion_matrix(pred, labels, 3)
    np.testing.assert_array_equal(c, [[1, 1, 0], [0, 2, 0], [1, 0, 0]])
    per_class, miou = heads.iou(c)
    # class 0: TP 1, FP 1, FN 1 -> 1/3; class 1: 2 / 3; class 2: 0 / 1.
    np.testing.assert_allclose(per_class, [100 / 3, 200 / 3, 0.0])
    assert miou == pytest.approx(100 / 3)
    with pytest.raises(ValueError, match="predictions"):
        heads.confusion_matrix(np.array([3]), np.array([0]), 3)


def _random_variables(net, *inputs, seed):
    """Random variables of the net's shapes, from NumPy (the tests need generic weights, not the
    initialiser's; skipping Flax's per-parameter RNG compiles saves seconds)."""
    rng = np.random.default_rng(seed)
    abstract = jax.eval_shape(net.init, jax.random.key(0), *inputs)

    def fill(path, leaf):
        if jax.tree_util.keystr(path).endswith("['var']"):
            return jnp.ones(leaf.shape, leaf.dtype)
        return jnp.asarray(0.3 * rng.standard_normal(leaf.shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


@pytest.fixture(scope="module")
def tiny_nets():
    """Both nets at 32x64, D = 16, width 4, each with one jitted train-mode loss and gradient
    (shared by the tests: one compile per net)."""
    rng = np.random.default_rng(5)
    f1 = jnp.asarray(rng.standard_normal((2, H, W, C)), jnp.float32)
    f2 = jnp.asarray(rng.standard_normal((2, H, W, C)), jnp.float32)
    skip = f1[:, ::4, ::4]
    target = jnp.full((2, H, W), 3.0)
    valid = jnp.ones((2, H, W), bool)
    labels = jnp.asarray(rng.integers(0, 5, (2, H, W)).astype(np.int32)).at[:, :4].set(255)
    # XLA's convolutions compile several times faster; the default ones are tested against them.
    disp = heads.DisparityNet(max_disparity=D, width=4, conv_impl="lax")
    seg = heads.SegmentationNet(n_classes=5, max_disparity=D, width=4, conv_impl="lax")
    disp_vars = _random_variables(disp, f1, f2, skip, seed=0)
    seg_vars = _random_variables(seg, f1, f2, skip, seed=1)

    def disp_loss(params, f1):
        out, _ = disp.apply({**disp_vars, "params": params}, f1, f2, skip, train=True, mutable=["batch_stats"])
        return heads.disparity_loss(out, target, valid), out

    def seg_loss(params):
        out, _ = seg.apply({**seg_vars, "params": params}, f1, f2, skip, train=True, mutable=["batch_stats"])
        return heads.segmentation_loss(out, labels), out

    return {"f": (f1, f2, skip), "disp_vars": disp_vars, "seg_vars": seg_vars,
            "disp_fn": jax.jit(jax.value_and_grad(disp_loss, argnums=(0, 1), has_aux=True),
                               compiler_options=FAST_COMPILE),
            "seg_fn": jax.jit(jax.value_and_grad(seg_loss, has_aux=True), compiler_options=FAST_COMPILE)}


def test_disparity_net_shapes_and_finite_gradients(tiny_nets):
    f1 = tiny_nets["f"][0]
    params = tiny_nets["disp_vars"]["params"]
    (value, out), (g_params, g_f1) = tiny_nets["disp_fn"](params, f1)
    assert out.shape == (3, 2, H, W)
    assert np.isfinite(float(value))
    leaves = jax.tree.leaves(g_params)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    assert sum(float(jnp.abs(g).sum()) for g in leaves) > 0
    assert np.isfinite(np.asarray(g_f1)).all() and float(jnp.abs(g_f1).sum()) > 0  # reaches the features
    assert float(jnp.abs(g_params["hourglass"]["skip"]["kernel"]).sum()) > 0  # the early skip is used
    # Disparities are expectations over levels 0 .. D - 1.
    assert float(out.min()) >= 0 and float(out.max()) <= D - 1


def test_intermediate_outputs_accumulate_like_psmnet(tiny_nets):
    """With classifiers 2 and 3 zeroed, cost2 = cost1 and cost3 = cost2: all three outputs agree,
    and with classifier 1 zeroed too the scores are flat (the regression gives (D - 1) / 2)."""
    f1 = tiny_nets["f"][0]
    hg = dict(tiny_nets["disp_vars"]["params"]["hourglass"])
    for k in (2, 3):
        hg[f"classif{k}_1"] = {"kernel": jnp.zeros_like(hg[f"classif{k}_1"]["kernel"])}
    (_, out), _ = tiny_nets["disp_fn"]({"hourglass": hg}, f1)
    out = np.asarray(out)
    np.testing.assert_allclose(out[0], out[2], atol=1e-5)
    np.testing.assert_allclose(out[1], out[2], atol=1e-5)
    assert np.abs(out[2] - (D - 1) / 2).max() > 0.01
    hg["classif1_1"] = {"kernel": jnp.zeros_like(hg["classif1_1"]["kernel"])}
    (_, flat), _ = tiny_nets["disp_fn"]({"hourglass": hg}, f1)
    np.testing.assert_allclose(np.asarray(flat), (D - 1) / 2, atol=1e-4)


def test_segmentation_net_shapes_and_finite_gradients(tiny_nets):
    (value, out), grads = tiny_nets["seg_fn"](tiny_nets["seg_vars"]["params"])
    assert out.shape == (3, 2, H, W, 5)
    assert np.isfinite(float(value)) and all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["hourglass"]["classif3_1"]["kernel"]).sum()) > 0
    f1, f2, _ = tiny_nets["f"]
    with pytest.raises(ValueError, match="n_classes"):
        jax.eval_shape(heads.SegmentationNet(n_classes=1, max_disparity=D).init, jax.random.key(0), f1, f2)


def test_d1_and_disparity_scores_hand_computed():
    gt = np.array([[10.0, 100.0, 50.0, 2.0, np.nan]])
    pred = np.array([[14.0, 104.0, 50.0, np.nan, 1.0]])  # errors 4 (> 3 px and > 5 %), 4 (< 5 %), 0, none
    valid = np.ones_like(gt, bool)
    assert heads.d1_error(pred, gt, valid) == pytest.approx(50.0)  # 2 outliers of 4 valid pixels
    s = heads.disparity_scores(pred, gt, valid)
    assert s["epe"] == pytest.approx(8 / 3) and s["density"] == pytest.approx(75.0)
    assert (s["bad_1"], s["bad_2"], s["bad_3"]) == pytest.approx((75.0, 75.0, 75.0))
    with pytest.raises(ValueError, match="share"):
        heads.d1_error(pred, gt[:, :2], valid)


def test_predict_pads_and_crops_back():
    import flax.linen as nn

    class Echo(nn.Module):
        """A parameter-free 'head' whose output is f1 - f2's first channel (3 copies)."""
        downsample: int = 4
        pooling: str = "average"

        def __call__(self, f1, f2, skip=None, train=False):
            assert f1.shape[1] % 16 == 0 and f1.shape[2] % 16 == 0 and skip.shape[1:3] == (f1.shape[1] // 4, f1.shape[2] // 4)
            return jnp.stack([f1[..., 0] - f2[..., 0]] * 3)

    rng = np.random.default_rng(7)
    f1, f2 = rng.standard_normal((2, 30, 37, 2)).astype(np.float32)
    out = heads.predict(Echo(), {}, f1, f2, skip=True)
    np.testing.assert_allclose(out, f1[..., 0] - f2[..., 0], atol=1e-6)


@pytest.mark.parametrize("stride", [1, 2])
def test_conv3d_matches_lax(stride):
    from sand_jax.heads.conv3d import conv3x3x3, conv_transpose3x3x3

    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.standard_normal((2, 4, 6, 8, 3)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, 3, 3, 5)), jnp.float32)
    dims = ("NDHWC", "DHWIO", "NDHWC")
    want = jax.lax.conv_general_dilated(x, w, (stride,) * 3, ((1, 1),) * 3, dimension_numbers=dims,
                                        precision="highest")
    np.testing.assert_allclose(np.asarray(conv3x3x3(x, w, stride)), np.asarray(want), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(conv3x3x3(x, w, stride, impl="lax")), np.asarray(want), rtol=1e-4, atol=1e-4)
    # PyTorch's ConvTranspose3d(k=3, s=2, padding=1, output_padding=1), as lax writes it.
    want_t = jax.lax.conv_transpose(x, w, (2, 2, 2), ((1, 2),) * 3, dimension_numbers=dims, precision="highest")
    got_t = conv_transpose3x3x3(x, w)
    assert got_t.shape == (2, 8, 12, 16, 5)
    np.testing.assert_allclose(np.asarray(conv_transpose3x3x3(x, w, impl="lax")), np.asarray(want_t), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(got_t), np.asarray(want_t), rtol=1e-4, atol=1e-4)


def test_distance_prior_is_the_normalised_wta_cost():
    """Against sand_jax.stereo's NumPy cost volume: -scale * C / mean_inside(C), OUTSIDE_SCORE
    where x - d < 0; its argmax is the WTA disparity."""
    from sand_jax import stereo
    from sand_jax.heads.hourglass import OUTSIDE_SCORE

    rng = np.random.default_rng(11)
    f1, f2 = rng.standard_normal((2, 1, 6, 20, 4)).astype(np.float32)
    f2[0, :, 3:18] = f1[0, :, 5:20]  # exact matches at d = 2 (distance 0)
    prior_fn = jax.jit(lambda a, b: heads.distance_prior(a, b, 8, jnp.float32(2.5)), compiler_options=FAST_COMPILE)
    prior = np.asarray(prior_fn(jnp.asarray(f1), jnp.asarray(f2)))[0]
    cost = stereo.cost_volume(f1[0], f2[0], 8)  # (H, W, D), inf outside
    inside = np.isfinite(cost)
    mean = np.where(inside, cost, 0).sum(-1, keepdims=True) / inside.sum(-1, keepdims=True)
    expected = np.where(inside, -2.5 * np.where(inside, cost, 0) / (mean + 1e-6), OUTSIDE_SCORE)
    np.testing.assert_allclose(np.moveaxis(prior, 0, -1), expected, rtol=1e-5, atol=1e-5)
    wta = stereo.wta_disparity(f1[0], f2[0], max_disparity=8).disparity
    np.testing.assert_array_equal(np.argmax(prior, axis=0), wta)
    # Finite gradients, also through exact matches and outside levels.
    g = jax.jit(jax.grad(lambda a, b: heads.distance_prior(a, b, 8, 2.5).clip(-100).sum(), argnums=(0, 1)),
                compiler_options=FAST_COMPILE)(jnp.asarray(f1), jnp.asarray(f2))
    assert all(np.isfinite(np.asarray(x)).all() for x in g)


def test_a_flat_hourglass_with_the_distance_prior_is_a_soft_wta():
    """With every classifier zeroed, the hourglass's scores are flat: the prediction is the soft
    argmin of the prior alone, sharpened by the learned scale (initially 10)."""
    rng = np.random.default_rng(12)
    f1 = jnp.asarray(rng.standard_normal((1, 16, 32, 3)), jnp.float32)
    f2 = jnp.asarray(rng.standard_normal((1, 16, 32, 3)), jnp.float32)
    net = heads.DisparityNet(max_disparity=16, width=2, conv_impl="lax", distance_prior=True)
    variables = _random_variables(net, f1, f2, None, seed=3)
    params = dict(variables["params"])
    hg = dict(params["hourglass"])
    for k in (1, 2, 3):
        hg[f"classif{k}_1"] = {"kernel": jnp.zeros_like(hg[f"classif{k}_1"]["kernel"])}
    params["hourglass"], params["prior_log_scale"] = hg, jnp.log(jnp.float32(10.0))
    out = jax.jit(lambda v: net.apply(v, f1, f2, None, train=False), compiler_options=FAST_COMPILE)(
        {**variables, "params": params})
    expected = heads.disparity_regression(heads.distance_prior(f1, f2, 16, jnp.float32(10.0)), axis=1)
    for o in np.asarray(out):
        np.testing.assert_allclose(o, np.asarray(expected), atol=1e-4)


def test_head_from_config_reads_the_level_placement_and_defaults_for_older_runs():
    config = {"task": "disparity", "max_disparity": 32, "width": 4, "pooling": "average"}
    assert heads.head_from_config(config).disparity_levels == "align_corners"  # runs before the field
    net = heads.head_from_config({**config, "disparity_levels": "exact"}, max_disparity=48)
    assert (net.disparity_levels, net.max_disparity) == ("exact", 48)
    with pytest.raises(ValueError, match="not a train.disparity config"):
        heads.head_from_config({"task": "disparity"})
