"""Transformation contracts of the newer jitted code: the 3-D heads, the jitted matchers, the
tiled features' compiled per-tile programs and the bfloat16 path.

Two kinds of checks:

- ``chex.variants`` with and without ``jax.jit`` of small pure functions (``conv3x3x3`` and its
  transpose, the disparity regression, the distance prior, the PoseNet loss, ``match_masked``,
  the bfloat16 ``conv2d``), each against an independent NumPy transcription, so that a function
  that behaves differently once traced fails here. The whole network in bfloat16 runs once,
  against the float32 map (a jitted variant of it would compile the network a second time);
- compilation counts: the library's own jitted functions (``heads.predict``'s cached apply,
  PoseNet's chunked ``predict`` and ``recompute_batch_stats``, ``init_net``, the matchers'
  ``_match_all``, the tiled encoder stages and decoder tile, ``features``' ``_features``)
  compile once for repeated calls with the same shapes (``_cache_size()`` of the ``jax.jit``
  object, counted as deltas over configurations no other test file uses), and a changed static
  argument or input shape compiles exactly one more program.

Every shape is tiny and each compiled program is shared by the tests that need it (module-level
caches: ``chex.TestCase`` classes take no pytest fixtures). The SAND network runs at one size,
131 x 20 (the smallest that cuts the tiled decoder into two tiles, ``tiling.MIN_TILE`` = 128),
with 4 descriptor dimensions, as in ``test_api``.
"""

from __future__ import annotations

import functools
import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax import _api, heads, matching, tiling
from sand_jax.nn import conv, inputs
from sand_jax.heads import conv3d, hourglass, inference, posenet
from sand_jax.evaluation.keypoint_matching import mutual_nearest_neighbours


def _counted(fn, counter: list):
    """``fn`` that appends to ``counter`` each time it runs in Python (once per trace under jit)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        counter.append(1)
        return fn(*args, **kwargs)

    return wrapped


def _random_like(abstract, seed: int, scale: float = 0.3):
    """Random variables of a Flax module's abstract shapes (NumPy draws: no initialiser to
    compile), positive batch-norm variances and scales."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "'var'" in name or "'scale'" in name:
            return jnp.asarray(rng.uniform(0.5, 1.5, leaf.shape), leaf.dtype)
        return jnp.asarray(scale * rng.standard_normal(leaf.shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


# ---------------------------------------------------------------------------------------------
# NumPy transcriptions (float64, loops: independent of the vectorised code)


def _np_conv3d(x, w, stride):
    """Zero-padded (1) 3x3x3 cross-correlation, one output voxel and tap at a time."""
    b, d, h, wd, _ = x.shape
    out_dhw = [(n - 1) // stride + 1 for n in (d, h, wd)]
    out = np.zeros((b, *out_dhw, w.shape[-1]))
    for i, j, k in np.ndindex(*out_dhw):
        for a, bb, c in np.ndindex(3, 3, 3):
            p, q, r = stride * i + a - 1, stride * j + bb - 1, stride * k + c - 1
            if 0 <= p < d and 0 <= q < h and 0 <= r < wd:
                out[:, i, j, k] += x[:, p, q, r] @ w[a, bb, c]
    return out


def _np_conv2d(x, w, stride):
    """Zero-padded (1) 3x3 cross-correlation, NHWC * HWIO."""
    b, h, wd, _ = x.shape
    out_hw = [(n - 1) // stride + 1 for n in (h, wd)]
    out = np.zeros((b, *out_hw, w.shape[-1]))
    for i, j in np.ndindex(*out_hw):
        for a, c in np.ndindex(3, 3):
            p, q = stride * i + a - 1, stride * j + c - 1
            if 0 <= p < h and 0 <= q < wd:
                out[:, i, j] += x[:, p, q] @ w[a, c]
    return out


def _np_conv_transpose3d(x, w):
    """The stride-2 transposed convolution as a scatter: input voxel ``i`` through tap ``k``
    lands at ``2 i + 1 - k`` (the gather form's dilate, pad (1, 2) and correlate, inverted)."""
    b, d, h, wd, _ = x.shape
    out = np.zeros((b, 2 * d, 2 * h, 2 * wd, w.shape[-1]))
    for i, j, k in np.ndindex(d, h, wd):
        for a, bb, c in np.ndindex(3, 3, 3):
            p, q, r = 2 * i + 1 - a, 2 * j + 1 - bb, 2 * k + 1 - c
            if 0 <= p < 2 * d and 0 <= q < 2 * h and 0 <= r < 2 * wd:
                out[:, p, q, r] += x[:, i, j, k] @ w[a, bb, c]
    return out


def _np_regression(scores, axis):
    s = np.moveaxis(np.asarray(scores, np.float64), axis, -1)
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return (p * np.arange(s.shape[-1])).sum(-1)


def _np_distance_prior(f1, f2, max_d, scale):
    b, h, w, _ = f1.shape
    out = np.full((b, max_d, h, w), hourglass.OUTSIDE_SCORE)
    for n, y, x in np.ndindex(b, h, w):
        levels = [d for d in range(max_d) if x - d >= 0]
        dist = np.array([np.linalg.norm(f1[n, y, x] - f2[n, y, x - d]) for d in levels], np.float64)
        out[n, levels, y, x] = -scale * dist / (dist.mean() + 1e-6)
    return out


def _np_pose_loss(x_hat, q_hat, x, q, beta):
    n = q_hat / np.linalg.norm(q_hat, axis=-1, keepdims=True)
    position = np.linalg.norm(x - x_hat, axis=-1)
    orientation = np.minimum(np.linalg.norm(q - n, axis=-1), np.linalg.norm(q + n, axis=-1))
    return position.mean() + beta * orientation.mean()


def _np_matches(d1, d2, th, binary=False):
    """Every mode of kornia's matchers by brute force: ``{mode: (scores (N1,), j (N1,), valid)}``."""
    if binary:
        a, b = np.unpackbits(d1, axis=-1).astype(np.float64), np.unpackbits(d2, axis=-1).astype(np.float64)
        dist = ((a[:, None] - b[None]) ** 2).sum(-1)  # Hamming bits
    else:
        dist = np.sqrt(((d1[:, None].astype(np.float64) - d2[None]) ** 2).sum(-1))
    rows = np.arange(len(d1))
    j = dist.argmin(1)  # the first of tied minima, as the matcher
    first = dist[rows, j]
    by_row, by_col = np.sort(dist, 1), np.sort(dist, 0)
    r12 = by_row[:, 0] / by_row[:, 1]
    r21 = (by_col[0] / by_col[1])[j]
    mutual = dist.argmin(0)[j] == rows
    return {"nn": (first, j, np.ones(len(d1), bool)), "mnn": (first, j, mutual),
            "snn": (r12, j, r12 <= th), "smnn": (np.maximum(r12, r21), j, mutual & (r12 <= th) & (r21 <= th))}


# ---------------------------------------------------------------------------------------------
# Shared inputs


@functools.lru_cache(maxsize=None)
def _heads_inputs():
    rng = np.random.default_rng(0)
    return {
        "x": rng.standard_normal((1, 3, 4, 5, 2)).astype(np.float32),
        "w": rng.standard_normal((3, 3, 3, 2, 3)).astype(np.float32),
        "xt": rng.standard_normal((1, 2, 3, 2, 2)).astype(np.float32),
        "scores": (3 * rng.standard_normal((2, 6, 3, 4))).astype(np.float32),
        "f1": rng.standard_normal((1, 2, 5, 3)).astype(np.float32),
        "f2": rng.standard_normal((1, 2, 5, 3)).astype(np.float32),
    }


# Float descriptors (13 x 7 against 11 x 7: sizes no other test file uses, so the compilation
# counts below start from programs of this file only) and packed binary ones.
_RNG = np.random.default_rng(1)
DESC1 = _RNG.standard_normal((13, 7)).astype(np.float32)
DESC2 = _RNG.standard_normal((11, 7)).astype(np.float32)
BIN1 = _RNG.integers(0, 256, (13, 4)).astype(np.uint8)
BIN2 = _RNG.integers(0, 256, (11, 4)).astype(np.uint8)
TH = 0.8
MODES = ("nn", "mnn", "snn", "smnn")

# The SAND network's one size here.
N_DIMS = 4
IMAGE_HW = (131, 20)
TILE = (128, 128)


@functools.lru_cache(maxsize=None)
def _sand():
    """``(variables, image, tiled float32 map)``: the tiled map (equal to the untiled one within
    1e-5, ``test_tiling``) is the float32 reference of the bfloat16 tests, so the float32 network
    is compiled once, tile by tile."""
    shapes = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), N_DIMS))
    rng = np.random.default_rng(4)

    def fill(path, leaf):  # kernels at fan-in scale (a map of moderate values), as test_api
        name = jax.tree_util.keystr(path)
        if "kernel" in name:
            return jnp.asarray(rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1])), leaf.dtype)
        if "'var'" in name or "'scale'" in name:
            return jnp.asarray(rng.uniform(0.5, 1.5, leaf.shape), leaf.dtype)
        return jnp.asarray(0.1 * rng.standard_normal(leaf.shape), leaf.dtype)

    variables = jax.tree_util.tree_map_with_path(fill, shapes)
    image = np.random.default_rng(5).random((*IMAGE_HW, 3), dtype=np.float32)
    return variables, image, np.asarray(tiling.features_tiled(variables, image, TILE))


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# ---------------------------------------------------------------------------------------------
# Heads: variants


class HeadsVariantsTest(chex.TestCase):
    """The heads' pure functions with and without ``jax.jit`` against NumPy loops (the
    arguments that shape the program are static under jit)."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_conv3x3x3_is_the_padded_cross_correlation(self):
        fn = self.variant(conv3d.conv3x3x3, static_argnames=("stride", "impl"))
        x, w = _heads_inputs()["x"], _heads_inputs()["w"]
        got = fn(x, w, stride=2, impl="matmul")  # stride 2 on odd sizes: ceil(n / 2)
        chex.assert_shape(got, (1, 2, 2, 3, 3))
        np.testing.assert_allclose(np.asarray(got), _np_conv3d(x, w, 2), rtol=1e-4, atol=1e-4)

    @chex.variants(with_jit=True, without_jit=True)
    def test_conv_transpose3x3x3_doubles_and_scatters(self):
        fn = self.variant(conv3d.conv_transpose3x3x3, static_argnames="impl")
        xt, w = _heads_inputs()["xt"], _heads_inputs()["w"]
        for impl in conv3d.CONV_IMPLS:
            got = fn(xt, w, impl=impl)
            chex.assert_shape(got, (1, 4, 6, 4, 3))
            np.testing.assert_allclose(np.asarray(got), _np_conv_transpose3d(xt, w), rtol=1e-4, atol=1e-4)

    @chex.variants(with_jit=True, without_jit=True)
    def test_disparity_regression_and_soft_argmin(self):
        regression = self.variant(heads.disparity_regression, static_argnames="axis")
        soft_argmin = self.variant(heads.soft_argmin, static_argnames="axis")
        s = _heads_inputs()["scores"]
        np.testing.assert_allclose(np.asarray(regression(s, axis=3)), _np_regression(s, 3), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(soft_argmin(-s, axis=1)), _np_regression(s, 1), rtol=1e-5, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_distance_prior_against_the_loop(self):
        prior = self.variant(heads.distance_prior, static_argnames="max_disparity")
        f1, f2 = _heads_inputs()["f1"], _heads_inputs()["f2"]
        got = prior(f1, f2, max_disparity=3, scale=jnp.float32(2.5))  # the scale is traced
        np.testing.assert_allclose(np.asarray(got), _np_distance_prior(f1, f2, 3, 2.5), rtol=1e-5, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_pose_loss_against_numpy(self):
        loss_fn = self.variant(posenet.pose_loss)  # beta traced: no recompilation per scene
        rng = np.random.default_rng(2)
        x_hat, x = rng.standard_normal((2, 5, 3)).astype(np.float32)
        q = rng.standard_normal((5, 4)).astype(np.float32)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        q_hat = (-3.0 * q + 0.3 * rng.standard_normal((5, 4))).astype(np.float32)  # the other sign
        for beta in (0.0, 120.0):
            loss, terms = loss_fn(x_hat, q_hat, x, q, beta=beta)
            np.testing.assert_allclose(float(loss), _np_pose_loss(x_hat, q_hat, x, q, beta), rtol=1e-5)
            assert set(terms) == {"position", "orientation"}


# ---------------------------------------------------------------------------------------------
# Heads: compilation counts


def test_a_users_jit_of_head_functions_traces_once_per_static_configuration():
    """Counted in Python: ``distance_prior`` under a user's ``jax.jit`` traces once for new
    values (the scale is traced), once more for a new ``max_disparity`` (static), and not again
    when that comes back; the PoseNet loss traces once for every ``beta`` (one program for all
    scenes)."""
    f1, f2 = _heads_inputs()["f1"], _heads_inputs()["f2"]
    traces = []
    prior = jax.jit(_counted(heads.distance_prior, traces), static_argnames="max_disparity")
    a = prior(f1, f2, max_disparity=3, scale=jnp.float32(2.5))
    prior(f1 + 1, 2 * f2, max_disparity=3, scale=jnp.float32(7.0))
    assert len(traces) == 1
    b = prior(f1, f2, max_disparity=2, scale=jnp.float32(2.5))
    prior(f1, f2, max_disparity=3, scale=jnp.float32(1.0))
    assert len(traces) == 2
    np.testing.assert_allclose(np.asarray(a), _np_distance_prior(f1, f2, 3, 2.5), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(b), _np_distance_prior(f1, f2, 2, 2.5), rtol=1e-5, atol=1e-5)
    rng = np.random.default_rng(11)
    x_hat, x = rng.standard_normal((2, 3, 3)).astype(np.float32)
    q_hat, q = rng.standard_normal((2, 3, 4)).astype(np.float32)

    @chex.assert_max_traces(n=1)
    def loss(beta):
        return posenet.pose_loss(x_hat, q_hat, x, q, beta=beta)[0]

    jitted = jax.jit(loss)
    try:
        values = [float(jitted(jnp.float32(beta))) for beta in (0.0, 120.0, 750.0)]
    finally:
        chex.clear_trace_counter()
    assert values[0] < values[1] < values[2]


@functools.lru_cache(maxsize=None)
def _tiny_disparity_net():
    # XLA's convolutions compile several times faster; conv3x3x3's default is checked above.
    net = heads.DisparityNet(max_disparity=16, width=2, conv_impl="lax")
    f = jnp.zeros((1, 16, 16, 3))
    abstract = jax.eval_shape(net.init, jax.random.key(0), f, f, f[:, ::4, ::4])
    return net, _random_like(abstract, seed=3)


def test_predict_compiles_once_per_padded_size():
    """``heads.predict`` pads to multiples of 16 and caches one jitted apply per equal head:
    16 x 16 and 14 x 13 maps, new values and a fresh but equal ``DisparityNet`` share one
    program."""
    net, variables = _tiny_disparity_net()
    apply = inference._apply_fn(net, True)
    before = apply._cache_size()
    rng = np.random.default_rng(6)
    f1, f2 = rng.standard_normal((2, 16, 16, 3)).astype(np.float32)
    out = heads.predict(net, variables, f1, f2, skip=True)
    same = heads.DisparityNet(max_disparity=16, width=2, conv_impl="lax")
    assert inference._apply_fn(same, True) is apply  # equal modules hash equal
    small = heads.predict(same, variables, f1[:14, :13], f2[:14, :13] + 1, skip=True)
    assert apply._cache_size() == before + 1  # width 2: no other test compiles this head
    assert out.shape == (16, 16) and small.shape == (14, 13)
    assert 0 <= out.min() and out.max() <= 15  # expectations over levels 0 .. D - 1
    assert np.isfinite(small).all() and not np.allclose(small, out[:14, :13])


@functools.lru_cache(maxsize=None)
def _tiny_posenet():
    net = posenet.PoseNet((1,), 2)
    inputs = np.random.default_rng(7).random((5, 8, 8, 3)).astype(np.float32)
    return net, _random_like(jax.eval_shape(net.init, jax.random.key(0), inputs), seed=7), inputs


def test_posenet_predict_pads_the_last_chunk_into_the_one_program():
    """``predict`` pads the last chunk: 5 inputs in chunks of 4 and then 3 inputs run one
    program; a new chunk size (a new input shape) compiles exactly one more."""
    net, head, inputs = _tiny_posenet()
    reference = {"position": np.array([1.0, 2.0, 3.0], np.float32), "quaternion": np.array([1.0, 0, 0, 0], np.float32)}
    apply = posenet._apply_fn((1,), 2)
    before = apply._cache_size()
    x5, q5 = posenet.predict(head, reference, inputs, blocks=(1,), width=2, chunk=4)  # chunks of 4 and 1
    x3, _ = posenet.predict(head, reference, inputs[:3], blocks=(1,), width=2, chunk=4)
    assert apply._cache_size() == before + 1  # width 2: no other test compiles this head
    assert x5.shape == (5, 3) and q5.shape == (5, 4)
    # Inference-mode batch norm: a row does not depend on the rows padded around it.
    np.testing.assert_allclose(x3, x5[:3], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(q5, axis=-1), 1.0, rtol=1e-6)
    x5_again, _ = posenet.predict(head, reference, inputs, blocks=(1,), width=2, chunk=5)
    posenet.predict(head, reference, inputs[:2], blocks=(1,), width=2, chunk=5)
    assert apply._cache_size() == before + 2
    np.testing.assert_allclose(x5_again, x5, rtol=1e-5, atol=1e-6)


def test_precise_bn_and_init_net_compile_once():
    """``recompute_batch_stats`` runs its batches (and a second split) through one program;
    ``init_net`` compiles one init per module, the key traced (``init_net`` is generic in the
    module: a tiny PoseNet stands in for the hourglass heads, whose init compiles for seconds)."""
    net, head, inputs = _tiny_posenet()
    moments = posenet._batch_moments_fn((1,), 2)
    before = moments._cache_size()
    stats = posenet.recompute_batch_stats(head, inputs, blocks=(1,), width=2, batch_size=2)  # 2 batches
    posenet.recompute_batch_stats(head, inputs[::-1].copy(), blocks=(1,), width=2, batch_size=2)
    assert moments._cache_size() == before + 1
    chex.assert_trees_all_equal_shapes_and_dtypes(stats, head)
    init = hourglass._jitted_init(net)
    before = init._cache_size()
    a = hourglass.init_net(jax.random.key(1), net, inputs[:2])
    b = hourglass.init_net(jax.random.key(2), net, inputs[:2])
    again = hourglass.init_net(jax.random.key(1), net, inputs[:2])
    assert init._cache_size() == before + 1
    assert hourglass._jitted_init(posenet.PoseNet((1,), 2)) is init  # an equal module: the same init
    chex.assert_trees_all_equal(a, again)
    assert not np.allclose(a["params"]["Conv_0"]["kernel"], b["params"]["Conv_0"]["kernel"])


# ---------------------------------------------------------------------------------------------
# Matching


def _match_every_mode(d1, d2, b1, b2):
    """``match_masked`` in each float mode and in binary nn / mnn: one pure function, so the
    jitted variant is one program."""
    out = {m: matching.match_masked(d1, d2, mode=m, th=TH) for m in MODES}
    out.update({f"binary_{m}": matching.match_masked(b1, b2, mode=m, binary=True) for m in ("nn", "mnn")})
    return out


class MatchingVariantsTest(chex.TestCase):
    """``match_masked`` ("static shapes: jittable") with and without ``jax.jit`` against brute
    force, and its mnn against ``keypoint_matching``'s NumPy matcher."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_every_mode_against_brute_force(self):
        got = self.variant(_match_every_mode)(DESC1, DESC2, BIN1, BIN2)
        want = _np_matches(DESC1, DESC2, TH)
        # No ratio lies within float32 rounding of the threshold (the sets are fixed).
        assert np.abs(want["snn"][0] - TH).min() > 1e-3 and np.abs(want["smnn"][0] - TH).min() > 1e-3
        for mode in MODES:
            scores, indices, valid = got[mode]
            chex.assert_shape((scores, indices, valid), [(13, 1), (13, 2), (13,)])
            np.testing.assert_array_equal(np.asarray(indices), np.stack([np.arange(13), want[mode][1]], 1))
            np.testing.assert_array_equal(np.asarray(valid), want[mode][2], err_msg=mode)
            np.testing.assert_allclose(np.asarray(scores)[:, 0], want[mode][0], rtol=1e-5, err_msg=mode)
        n_valid = {m: int(np.sum(want[m][2])) for m in MODES}  # the modes really differ here
        assert 0 < n_valid["smnn"] < n_valid["mnn"] < n_valid["nn"] and 0 < n_valid["snn"] < n_valid["nn"]
        _, idx, valid = got["mnn"]
        np.testing.assert_array_equal(np.asarray(idx)[np.asarray(valid)], mutual_nearest_neighbours(DESC1, DESC2))
        want_bin = _np_matches(BIN1, BIN2, TH, binary=True)
        for mode in ("nn", "mnn"):
            scores, indices, valid = got[f"binary_{mode}"]
            np.testing.assert_array_equal(np.asarray(indices)[:, 1], want_bin[mode][1])  # first of ties
            np.testing.assert_array_equal(np.asarray(valid), want_bin[mode][2])
            np.testing.assert_array_equal(np.asarray(scores)[:, 0], want_bin[mode][0])  # exact bits


def test_one_compiled_matcher_serves_every_mode_threshold_and_value():
    """The four public matchers, any threshold, masks and new values at one (N1, N2): one
    program of ``_match_all`` (the modes are selections of one candidate set, the threshold
    is traced); a new ``chunk_rows`` (static) compiles exactly one more."""
    matching.match_nn(DESC1, DESC2)
    before = matching._match_all._cache_size()
    _, nn = matching.match_nn(DESC1, DESC2)
    np.testing.assert_array_equal(nn[:, 1], _np_matches(DESC1, DESC2, TH)["nn"][1])
    matching.match_mnn(2 * DESC1, DESC2)
    matching.match_snn(DESC1, DESC2 + 1, 0.5)
    matching.match_smnn(DESC1, DESC2, 0.99)
    matching.match_masked(DESC1, DESC2, mode="snn", th=0.3, mask1=np.arange(13) < 9, mask2=np.arange(11) > 2)
    assert matching._match_all._cache_size() == before
    _, chunked = matching.match_nn(DESC1, DESC2, chunk_rows=3)
    matching.match_smnn(DESC1, DESC2, 0.7, chunk_rows=3)
    assert matching._match_all._cache_size() == before + 1
    np.testing.assert_array_equal(chunked, nn)  # chunking changes the program, not the result


def test_row_counts_in_one_bucket_share_one_compiled_matcher():
    """Keypoint counts that change every frame but fall in one bucket (17..20 rows pad to 20)
    reuse one program: the padding happens before the compiled call, which never sees N1."""
    d1 = np.random.default_rng(3).normal(size=(20, 7)).astype(np.float32)
    matching.match_nn(d1[:17], DESC2)
    before = matching._match_all._cache_size()
    for n in (18, 19, 20):
        _, got = matching.match_nn(d1[:n], DESC2)
        np.testing.assert_array_equal(got[:, 1], _np_matches(d1[:n], DESC2, TH)["nn"][1])
    assert matching._match_all._cache_size() == before


# ---------------------------------------------------------------------------------------------
# Tiling


def test_tiled_programs_compile_once_and_are_reused():
    """``features_tiled`` cuts 131 x 20 into two decoder tiles and stage 0 into two crops: one
    program per encoder stage, one for the pyramid, one decoder tile program for both tiles
    (origins and taps are traced); a second image of the same size compiles nothing."""
    plan = tiling.tile_plan(IMAGE_HW, TILE)
    assert len(plan["decoder_tiles"][0]) == 2 and len(plan["stages"][0]["crops"][0]) == 2
    fns = {"stage": tiling._run_stage, "pyramid": tiling._pyramid, "decode": tiling._decode_tile, "put": tiling._put}
    built_here = _sand.cache_info().currsize == 0
    before = {k: f._cache_size() for k, f in fns.items()}
    variables, image, first = _sand()
    after = {k: f._cache_size() for k, f in fns.items()}
    if built_here:  # the first tiled map of this worker (loadfile: this file's tests run in order)
        assert {k: after[k] - before[k] for k in fns} == {"stage": 3, "pyramid": 1, "decode": 1, "put": 1}
    # Another image, as uint8 (converted to the same float32 programs).
    other = (np.random.default_rng(9).random((*IMAGE_HW, 3)) * 255).astype(np.uint8)
    second = tiling.features_tiled(variables, other, TILE)
    assert {k: f._cache_size() for k, f in fns.items()} == after
    chex.assert_shape((first, second), (*IMAGE_HW, N_DIMS))
    chex.assert_tree_all_finite(second)
    assert _rel(second, first) > 0.01


def test_features_tiled_refuses_to_be_traced():
    """It stitches on the host: under ``jax.jit`` a one-line ValueError, not a tracer leak."""
    variables, image, _ = _sand()
    with pytest.raises(ValueError, match="cannot run under a transformation"):
        jax.jit(lambda v, x: tiling.features_tiled(v, x, TILE))(variables, image)


# ---------------------------------------------------------------------------------------------
# bfloat16


def _bf16_features(variables, images, dtype):
    # On CPUs without oneDNN's bfloat16 the convolutions take XLA's float32 path (and say so).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "bfloat16 convolutions run on XLA", RuntimeWarning)
        return sand_jax.features(variables, images, dtype=dtype)


class Bf16ConvVariantsTest(chex.TestCase):
    """The convolution that carries the compute dtype (``conv.conv2d`` on a bfloat16 input: the
    oneDNN custom call or, without it, XLA's path) with and without ``jax.jit``: the float32
    convolution of the operands rounded to bfloat16, returned as float32.

    Without oneDNN (AVX2) the result is rounded to bfloat16 once before the widening when the
    convolution runs op by op, but not under ``jax.jit`` (XLA drops the bf16 -> f32 round trip:
    ``xla_allow_excess_precision``), so the bound allows one bfloat16 rounding of the result."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_bf16_conv2d_is_the_float32_conv_of_rounded_operands(self):
        rng = np.random.default_rng(10)
        x = jnp.asarray(rng.random((1, 7, 6, 4)), jnp.bfloat16)
        w = jnp.asarray(rng.standard_normal((3, 3, 4, 5)), jnp.float32)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "bfloat16 convolutions run on XLA", RuntimeWarning)
            got = self.variant(conv.conv2d, static_argnames=("stride", "impl"))(x, w, stride=2, impl="custom")
        chex.assert_type(got, jnp.float32)
        chex.assert_shape(got, (1, 4, 3, 5))
        xr = np.asarray(x, np.float64)
        wr = np.asarray(w.astype(jnp.bfloat16), np.float64)  # the kernel rounded too
        want = _np_conv2d(xr, wr, 2)
        np.testing.assert_allclose(np.asarray(got), want, rtol=2.0**-8, atol=1e-6)
        unrounded = _np_conv2d(xr, np.asarray(w, np.float64), 2)  # the float32 kernel: not what runs
        assert np.abs(np.asarray(got) - unrounded).max() > 1e-3


def _bf16_features(variables, images, dtype):
    # On CPUs without oneDNN's bfloat16 the convolutions take XLA's float32 path (and say so).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "bfloat16 convolutions run on XLA", RuntimeWarning)
        return sand_jax.features(variables, images, dtype=dtype)


def test_bf16_features_are_one_program_near_the_float32_map():
    """``features(dtype=bfloat16)``: float32 out, within bfloat16's error of the float32 map
    (the tiled one, equal to the untiled within 1e-5); the dtype is canonicalised before
    ``_features`` (static), so jnp.bfloat16 and 'bfloat16', float or uint8 images, share one
    compiled program."""
    variables, image, ref = _sand()
    got = _bf16_features(variables, image, jnp.bfloat16)
    chex.assert_shape(got, ref.shape)
    chex.assert_type(got, jnp.float32)
    chex.assert_tree_all_finite(got)
    # Measured 1.1e-2 (relative L2) for these random weights (5e-3 to 3e-2 for others: about
    # sqrt(layers) roundings of 2**-9); the tiled float32 map against the untiled: 7e-7.
    assert 1e-3 < _rel(got, ref) < 3e-2
    before = _api._features._cache_size()
    same = _bf16_features(variables, image, "bfloat16")
    _bf16_features(variables, (image * 255).astype(np.uint8), jnp.dtype("bfloat16"))
    assert _api._features._cache_size() == before
    chex.assert_trees_all_equal(same, got)


def test_apply_train_bf16_convolves_in_bfloat16_and_returns_float32():
    """Traced only (no compile): the training-mode program computes in bfloat16 (the float32
    program holds no bfloat16 value: ``apply_train``'s default), and the dense map and batch
    statistics are float32."""
    variables, image, _ = _sand()
    x = jnp.asarray(image[None, :16, :16])
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "bfloat16 convolutions run on XLA", RuntimeWarning)
        bf16 = jax.make_jaxpr(lambda v, x: sand_jax.apply_train(v, x, dtype=jnp.bfloat16))(variables, x)
    assert "bf16[" in str(bf16)
    dense, stats = bf16.out_avals[0], bf16.out_avals[1:]
    assert dense.dtype == jnp.float32 and dense.shape == (1, 16, 16, N_DIMS)
    assert stats and all(a.dtype == jnp.float32 for a in stats)


def test_value_check_compiles_the_weights_once_across_image_shapes():
    """features' boundary check: the weights' finiteness is one program per architecture, so
    a new image shape compiles only the small image summary."""
    variables = {"params": {"a": jnp.ones((3, 4)), "b": jnp.zeros((5,))}, "batch_stats": {"m": jnp.ones((2,))}}
    inputs.check_values(variables, jnp.zeros((1, 5, 6, 3)))
    before = inputs._weights_finite._cache_size()
    for hw in ((7, 3), (2, 9)):
        inputs.check_values(variables, jnp.full((1, *hw, 3), 0.5))
    assert inputs._weights_finite._cache_size() == before
    bad = {**variables, "params": {"a": jnp.full((3, 4), jnp.nan), "b": jnp.zeros((5,))}}
    with pytest.raises(ValueError, match="non-finite"):
        inputs.check_values(bad, jnp.zeros((1, 5, 6, 3)))
