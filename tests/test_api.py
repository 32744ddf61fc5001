"""The functional API: ``features`` input handling, jit/grad, compilation reuse, ``sample``.

The pure functions (``features``, ``sample``, ``normalize_groups``) are checked under
``chex.variants`` with and without ``jax.jit``. Each variant is given the library function
itself (not a fresh lambda), so ``jax.jit`` reuses one compiled program per input shape across
the tests of this module.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax import _api
from sand_jax.nn.network import DEFAULT_PADDING

import numpy_reference  # tests/ is on sys.path under pytest

N_DIMS = 4
HW = (9, 11)


def _random_variables(n_dims, seed=0):
    """Variables with the structure of ``init`` (traced, not compiled: fast) and random values
    of a moderate scale (positive variances)."""
    shapes = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), n_dims))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "kernel" in name:
            fan_in = int(np.prod(leaf.shape[:-1]))
            return jnp.asarray(rng.standard_normal(leaf.shape, np.float32) / np.sqrt(fan_in))
        if "'var'" in name or "'scale'" in name:
            return jnp.asarray(rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32))
        return jnp.asarray(0.1 * rng.standard_normal(leaf.shape, np.float32))

    return jax.tree_util.tree_map_with_path(fill, shapes)


@functools.lru_cache(maxsize=None)
def _shared():
    """``(variables, rgb, ref)``, made once for the pytest fixtures and the chex test classes
    (``unittest`` classes take no pytest fixtures); ``ref`` is ``features`` of the (H, W, 3)
    float image, computed eagerly once."""
    variables = _random_variables(N_DIMS)
    rgb = np.random.default_rng(0).random((*HW, 3), dtype=np.float32)
    return variables, rgb, np.asarray(sand_jax.features(variables, rgb))


@pytest.fixture(scope="module")
def variables():
    return _shared()[0]


@pytest.fixture(scope="module")
def rgb():
    return _shared()[1]


@pytest.fixture(scope="module")
def ref():
    return _shared()[2]


def _same(a, b, atol=1e-6):
    """Equal up to ``atol`` relative to the largest magnitude of ``b`` (and at least ``atol``)."""
    b = np.asarray(b)
    scale = max(1.0, float(np.max(np.abs(b)))) if b.size else 1.0
    chex.assert_trees_all_close(np.asarray(a), b, rtol=0, atol=atol * scale)


# ---------------------------------------------------------------------------------------------
# features: shapes, dtypes and input conversions


def test_init_shapes():
    # eval_shape: the structure and dtypes without compiling the initialiser (slow on 2 CPUs).
    variables = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), N_DIMS))
    assert set(variables) == {"params", "batch_stats"}
    assert sand_jax.n_dims_of(variables) == N_DIMS
    chex.assert_shape(variables["params"]["final"]["kernel"], (1, 1, 32, N_DIMS))
    n_params = sum(leaf.size for leaf in jax.tree.leaves(variables["params"]))
    # About 3.34 M parameters (the count of the published 32-D PyTorch network; the final 1x1
    # convolution's 32 * n_dims + n_dims are a negligible part of it).
    assert abs(n_params - 3.34e6) < 0.01e6
    chex.assert_type(jax.tree.leaves(variables), jnp.float32)
    with pytest.raises(ValueError, match="n_dims"):
        sand_jax.init(jax.random.key(0), 0)


def test_unbatched_rgb(ref):
    chex.assert_shape(ref, (*HW, N_DIMS))
    chex.assert_type(ref, np.float32)
    chex.assert_tree_all_finite(ref)


def test_batched_rgb(variables, rgb, ref):
    other = rgb[::-1].copy()
    out = sand_jax.features(variables, np.stack([rgb, other]))
    chex.assert_shape(out, (2, *HW, N_DIMS))
    chex.assert_type(out, jnp.float32)
    _same(out[0], ref, atol=1e-5)
    assert not np.allclose(out[1], ref)  # the batch elements are independent images


def test_grey_is_replicated(variables, rgb, ref):
    grey = rgb[..., 0]
    expect = sand_jax.features(variables, np.repeat(grey[..., None], 3, axis=-1))
    for image in (grey, grey[..., None]):
        out = sand_jax.features(variables, image)
        chex.assert_shape(out, (*HW, N_DIMS))
        _same(out, expect)


def test_rgba_drops_alpha(variables, rgb, ref):
    alpha = np.random.default_rng(1).random((*HW, 1), dtype=np.float32)
    out = sand_jax.features(variables, np.concatenate([rgb, alpha], axis=-1))
    chex.assert_shape(out, (*HW, N_DIMS))
    _same(out, ref)


def test_uint8_is_value_over_255(variables):
    u8 = np.random.default_rng(2).integers(0, 256, (*HW, 3), dtype=np.uint8)
    batch, batched = sand_jax.prepare_images(u8)
    assert not batched
    chex.assert_shape(batch, (1, *HW, 3))
    chex.assert_type(batch, jnp.float32)
    # XLA divides by 255 as a multiply by 1/255: equal to within one float32 ulp.
    chex.assert_trees_all_close(np.asarray(batch[0]), u8.astype(np.float32) / 255.0, rtol=0, atol=6e-8)
    out = sand_jax.features(variables, u8)
    _same(out, sand_jax.features(variables, u8.astype(np.float32) / 255.0), atol=1e-5)
    chex.assert_type(out, jnp.float32)


def test_other_float_dtypes_are_accepted(variables, rgb, ref):
    _same(sand_jax.features(variables, rgb.astype(np.float64)), ref)
    out = sand_jax.features(variables, jnp.asarray(rgb, jnp.bfloat16))
    chex.assert_type(out, jnp.float32)
    chex.assert_shape(out, ref.shape)


@pytest.mark.parametrize(
    "shape",
    [
        (7,),
        (1, 2, 9, 11, 3),
        (0, 11, 3),
        (9, 0),
        (2, 0, 11, 3),
        (9, 11, 2),
        (9, 11, 5),
    ],
    ids=["1-D", "5-D", "empty-H", "empty-grey", "empty-batch", "2-channel", "5-channel"],
)
def test_bad_shapes_name_the_shape(variables, shape):
    with pytest.raises(ValueError, match=repr(shape).replace("(", r"\(").replace(")", r"\)")):
        sand_jax.features(variables, np.zeros(shape, np.float32))


@pytest.mark.parametrize("dtype", [np.int32, np.int64, np.uint16, np.bool_, np.complex64])
def test_bad_dtypes_are_refused(variables, dtype):
    with pytest.raises(ValueError, match=np.dtype(dtype).name):
        sand_jax.features(variables, np.zeros((*HW, 3), dtype))


@pytest.mark.parametrize("hw", [(5, 7), (1, 1)])
def test_tiny_images_work(variables, hw):
    """Under a window per axis the pyramid pools the whole axis (``avg_pool_floor``)."""
    out = sand_jax.features(variables, np.full((*hw, 3), 0.5, np.float32))
    chex.assert_shape(out, (*hw, N_DIMS))
    chex.assert_tree_all_finite(out)


def test_avg_pool_floor_falls_back_to_whole_axis():
    from sand_jax.nn.network import avg_pool_floor

    x = jnp.arange(2 * 5 * 70 * 3, dtype=jnp.float32).reshape(2, 5, 70, 3)
    out = avg_pool_floor(x, 64)
    # H = 5 < 64: whole axis; W = 70 >= 64: one window of 64, the last 6 columns dropped.
    chex.assert_shape(out, (2, 1, 1, 3))
    _same(out[:, 0, 0], x[:, :, :64].mean(axis=(1, 2)), atol=1e-3)
    out = avg_pool_floor(x, 2)
    chex.assert_shape(out, (2, 2, 35, 3))  # floor(5 / 2) rows
    _same(out[0, 1, 3], x[0, 2:4, 6:8].mean(axis=(0, 1)))


# ---------------------------------------------------------------------------------------------
# Transformations and compilation reuse


class FeaturesVariantsTest(chex.TestCase):
    """``features`` with and without ``jax.jit`` (``padding`` is static: bound by name).

    One input only: under jit every input shape and dtype compiles the whole network again
    (the other conversions are static shape and dtype logic, run eagerly above).
    """

    @chex.variants(with_jit=True, without_jit=True)
    def test_jit_through_features(self):
        variables, rgb, ref = _shared()
        fn = self.variant(sand_jax.features, static_argnames="padding")
        out = fn(variables, rgb, padding=DEFAULT_PADDING)
        chex.assert_shape(out, (*HW, N_DIMS))
        chex.assert_type(out, jnp.float32)
        chex.assert_tree_all_finite(out)
        _same(out, ref, atol=1e-5)


def test_grad_through_features(variables, rgb):
    """One compiled gradient, with respect to the image and the parameters."""

    def loss(params, x):
        return jnp.sum(sand_jax.features({**variables, "params": params}, x)[..., 0] ** 2)

    g_params, g = jax.grad(loss, argnums=(0, 1))(variables["params"], jnp.asarray(rgb))
    chex.assert_trees_all_equal_shapes_and_dtypes(g_params, variables["params"])
    chex.assert_tree_all_finite(g_params)
    assert np.any(np.asarray(g_params["final"]["kernel"]) != 0)
    chex.assert_shape(g, rgb.shape)
    chex.assert_type(g, jnp.float32)
    chex.assert_tree_all_finite(g)
    g = np.asarray(g)
    assert np.any(g != 0)
    # A directional finite-difference check (float32: loose tolerance).
    d = np.random.default_rng(3).standard_normal(rgb.shape).astype(np.float32)
    eps = 1e-3
    fwd = lambda x: loss(variables["params"], x)  # noqa: E731 (same program as `ref`)
    fd = (fwd(rgb + eps * d) - fwd(rgb - eps * d)) / (2 * eps)
    chex.assert_trees_all_close(float(fd), float(np.sum(g * d)), rtol=2e-2)


def test_no_retracing_for_same_shapes(variables, rgb, ref):
    before = _api._features._cache_size()
    for i in range(4):
        out = sand_jax.features(variables, rgb * (1 - 0.01 * i))
        out = sand_jax.features(variables, (rgb * 255).astype(np.uint8))  # converted: same program
    assert _api._features._cache_size() == before  # `ref` compiled this shape already
    chex.assert_shape(out, ref.shape)

    @chex.assert_max_traces(n=1)
    def wrapped(v, x):
        return sand_jax.features(v, x)

    jitted = jax.jit(wrapped)
    for i in range(3):
        jitted(variables, rgb * (1 - 0.01 * i))
    chex.clear_trace_counter()


# ---------------------------------------------------------------------------------------------
# sample: bilinear interpolation

# (H=3, W=4, C=2) with arbitrary values.
DENSE = np.random.default_rng(4).standard_normal((3, 4, 2)).astype(np.float32)

_bilinear = numpy_reference.bilinear


class SampleTest(chex.TestCase):
    """``sample`` with and without ``jax.jit`` against exact and hand-computed values and the
    NumPy transcription ``numpy_reference.bilinear``."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_at_integers_is_exact(self):
        sample, dense = self.variant(sand_jax.sample), DENSE
        h, w, _ = dense.shape
        pts = np.array([(x, y) for y in range(h) for x in range(w)], np.float32)
        out = np.asarray(sample(dense, pts))
        expect = np.stack([dense[y, x] for y in range(h) for x in range(w)])
        chex.assert_trees_all_equal(out, expect)  # exactly, last row and column included

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_half_pixels(self):
        sample, dense = self.variant(sand_jax.sample), DENSE
        out = np.asarray(sample(dense, np.array([[0.5, 0.5], [2.5, 1.5], [1.0, 0.5]], np.float32)))
        _same(out[0], dense[0:2, 0:2].mean(axis=(0, 1)))
        _same(out[1], dense[1:3, 2:4].mean(axis=(0, 1)))
        _same(out[2], 0.5 * (dense[0, 1] + dense[1, 1]))
        # An asymmetric point: weights 0.75 / 0.25 along x, 0.2 / 0.8 along y.
        _same(sample(dense, np.array([1.25, 1.8], np.float32)), _bilinear(dense, 1.25, 1.8))

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_linear_map_is_reproduced(self):
        sample = self.variant(sand_jax.sample)
        yy, xx = np.mgrid[0:5, 0:6].astype(np.float32)
        lin = np.stack([3 * xx - 2 * yy + 1, xx * 0 + 7], axis=-1)  # bilinear interpolation is exact
        pts = np.random.default_rng(5).uniform([0, 0], [5, 4], (50, 2)).astype(np.float32)
        out = np.asarray(sample(lin, pts))
        _same(out[:, 0], 3 * pts[:, 0] - 2 * pts[:, 1] + 1, atol=1e-5)
        _same(out[:, 1], 7.0)

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_clamps_to_the_border(self):
        sample, dense = self.variant(sand_jax.sample), DENSE
        h, w, _ = dense.shape
        pts = np.array([[-3.0, 1.0], [w + 5.0, h + 5.0], [1.5, -0.7], [-1, -1], [2.5, 10.0]], np.float32)
        out = np.asarray(sample(dense, pts))
        _same(out[0], dense[1, 0])
        _same(out[1], dense[h - 1, w - 1])
        _same(out[2], 0.5 * (dense[0, 1] + dense[0, 2]))
        _same(out[3], dense[0, 0])
        _same(out[4], 0.5 * (dense[h - 1, 2] + dense[h - 1, 3]))

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_one_pixel_and_one_row_maps(self):
        sample = self.variant(sand_jax.sample)
        one = np.array([[[2.0, -1.0]]], np.float32)
        out = sample(one, np.array([[0.0, 0.0], [0.3, 0.7], [-2, 5]], np.float32))
        _same(out, np.tile(one[0, 0], (3, 1)))
        row = np.arange(5, dtype=np.float32).reshape(1, 5, 1)
        _same(sample(row, np.array([[2.5, 0.0], [3.0, 0.4], [4.0, 0.0]], np.float32))[:, 0],
              [2.5, 3.0, 4.0])

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_shapes_and_batches(self):
        sample, dense = self.variant(sand_jax.sample), DENSE
        rng = np.random.default_rng(6)
        pts = rng.uniform(-1, 4, (5, 3, 2)).astype(np.float32)  # any leading shape
        out = np.asarray(sample(dense, pts))
        chex.assert_shape(out, (5, 3, 2))
        chex.assert_type(out, np.float32)
        for i in range(5):
            for j in range(3):
                _same(out[i, j], _bilinear(dense, *pts[i, j]))
        chex.assert_shape(sample(dense, pts[0, 0]), (2,))

        batch = np.stack([dense, -2 * dense])
        bpts = rng.uniform(0, 3, (2, 7, 2)).astype(np.float32)
        bout = np.asarray(sample(batch, bpts))
        chex.assert_shape(bout, (2, 7, 2))
        for b in range(2):
            for n in range(7):
                _same(bout[b, n], _bilinear(batch[b], *bpts[b, n]))
        chex.assert_shape(sample(batch, rng.uniform(0, 3, (2, 4, 6, 2))), (2, 4, 6, 2))

    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_errors(self):
        sample, dense = self.variant(sand_jax.sample), DENSE
        # The checks look at static shapes only: under jit they raise while tracing.
        with pytest.raises(ValueError, match="last axis of 2"):
            sample(dense, np.zeros((4, 3), np.float32))
        with pytest.raises(ValueError, match="same B"):
            sample(np.stack([dense, dense]), np.zeros((3, 4, 2), np.float32))
        with pytest.raises(ValueError, match=r"\(3, 4\)"):
            sample(dense[..., 0], np.zeros((4, 2), np.float32))


def test_sample_jit_and_grad():
    """Jitted equals eager, and the gradient is the interpolation weights (not a variant test:
    it states both transformations itself)."""
    dense = DENSE
    pts = jnp.array([[1.25, 0.5], [2.0, 1.0]], jnp.float32)
    jitted = jax.jit(sand_jax.sample)
    _same(jitted(dense, pts), sand_jax.sample(dense, pts))
    g = jax.grad(lambda d: jnp.sum(sand_jax.sample(d, pts)[:, 0]))(jnp.asarray(dense))
    chex.assert_tree_all_finite(g)
    # d/d dense of a bilinear sample is its interpolation weights.
    expect = np.zeros_like(dense)
    expect[0, 1, 0] += 0.75 * 0.5
    expect[0, 2, 0] += 0.25 * 0.5
    expect[1, 1, 0] += 0.75 * 0.5
    expect[1, 2, 0] += 0.25 * 0.5
    expect[1, 2, 0] += 1.0
    _same(g, expect)


class NormalizeGroupsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_normalize_groups_against_numpy(self):
        # group_sizes decides the slicing: static under jit.
        normalize = self.variant(sand_jax.normalize_groups, static_argnums=1)
        rng = np.random.default_rng(0)
        d = rng.normal(size=(4, 5, 7)).astype(np.float32)
        out = np.asarray(normalize(d, (3, 4)))
        chex.assert_shape(out, d.shape)
        chex.assert_type(out, np.float32)
        want = np.concatenate([d[..., :3] / np.linalg.norm(d[..., :3], axis=-1, keepdims=True),
                               d[..., 3:] / np.linalg.norm(d[..., 3:], axis=-1, keepdims=True)], -1)
        chex.assert_trees_all_close(out, want, rtol=1e-5)
        with pytest.raises(ValueError, match="group_sizes"):
            normalize(d, (3, 3))
