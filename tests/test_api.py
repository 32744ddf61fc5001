"""The functional API: ``features`` input handling, jit/grad, compilation reuse, ``sample``."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax import _api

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


@pytest.fixture(scope="module")
def variables():
    return _random_variables(N_DIMS)


@pytest.fixture(scope="module")
def rgb():
    return np.random.default_rng(0).random((*HW, 3), dtype=np.float32)


@pytest.fixture(scope="module")
def ref(variables, rgb):
    """features of the (H, W, 3) float image, computed once."""
    return np.asarray(sand_jax.features(variables, rgb))


def _same(a, b, atol=1e-6):
    """Equal up to ``atol`` relative to the largest magnitude of ``b`` (and at least ``atol``)."""
    b = np.asarray(b)
    scale = max(1.0, float(np.max(np.abs(b)))) if b.size else 1.0
    np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=atol * scale)


# ---------------------------------------------------------------------------------------------
# features: shapes, dtypes and input conversions


def test_init_shapes():
    # eval_shape: the structure and dtypes without compiling the initialiser (slow on 2 CPUs).
    variables = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), N_DIMS))
    assert set(variables) == {"params", "batch_stats"}
    assert sand_jax.n_dims_of(variables) == N_DIMS
    assert variables["params"]["final"]["kernel"].shape == (1, 1, 32, N_DIMS)
    n_params = sum(leaf.size for leaf in jax.tree.leaves(variables["params"]))
    assert abs(n_params - 3.34e6) < 0.01e6  # network.md: about 3.34 M parameters (32-D)
    for leaf in jax.tree.leaves(variables):
        assert leaf.dtype == jnp.float32
    with pytest.raises(ValueError, match="n_dims"):
        sand_jax.init(jax.random.key(0), 0)


def test_unbatched_rgb(ref):
    assert ref.shape == (*HW, N_DIMS) and ref.dtype == np.float32
    assert np.all(np.isfinite(ref))


def test_batched_rgb(variables, rgb, ref):
    other = rgb[::-1].copy()
    out = sand_jax.features(variables, np.stack([rgb, other]))
    assert out.shape == (2, *HW, N_DIMS) and out.dtype == jnp.float32
    _same(out[0], ref, atol=1e-5)
    assert not np.allclose(out[1], ref)  # the batch elements are independent images


def test_grey_is_replicated(variables, rgb, ref):
    grey = rgb[..., 0]
    expect = sand_jax.features(variables, np.repeat(grey[..., None], 3, axis=-1))
    for image in (grey, grey[..., None]):
        out = sand_jax.features(variables, image)
        assert out.shape == (*HW, N_DIMS)
        _same(out, expect)


def test_rgba_drops_alpha(variables, rgb, ref):
    alpha = np.random.default_rng(1).random((*HW, 1), dtype=np.float32)
    out = sand_jax.features(variables, np.concatenate([rgb, alpha], axis=-1))
    assert out.shape == (*HW, N_DIMS)
    _same(out, ref)


def test_uint8_is_value_over_255(variables):
    u8 = np.random.default_rng(2).integers(0, 256, (*HW, 3), dtype=np.uint8)
    batch, batched = sand_jax.prepare_images(u8)
    assert not batched and batch.shape == (1, *HW, 3) and batch.dtype == jnp.float32
    # XLA divides by 255 as a multiply by 1/255: equal to within one float32 ulp.
    np.testing.assert_allclose(np.asarray(batch[0]), u8.astype(np.float32) / 255.0, rtol=0, atol=6e-8)
    out = sand_jax.features(variables, u8)
    _same(out, sand_jax.features(variables, u8.astype(np.float32) / 255.0), atol=1e-5)
    assert out.dtype == jnp.float32


def test_other_float_dtypes_are_accepted(variables, rgb, ref):
    _same(sand_jax.features(variables, rgb.astype(np.float64)), ref)
    out = sand_jax.features(variables, jnp.asarray(rgb, jnp.bfloat16))
    assert out.dtype == jnp.float32 and out.shape == ref.shape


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
    assert out.shape == (*hw, N_DIMS)
    assert np.all(np.isfinite(np.asarray(out)))


def test_avg_pool_floor_falls_back_to_whole_axis():
    from sand_jax.network import avg_pool_floor

    x = jnp.arange(2 * 5 * 70 * 3, dtype=jnp.float32).reshape(2, 5, 70, 3)
    out = avg_pool_floor(x, 64)
    # H = 5 < 64: whole axis; W = 70 >= 64: one window of 64, the last 6 columns dropped.
    assert out.shape == (2, 1, 1, 3)
    _same(out[:, 0, 0], x[:, :, :64].mean(axis=(1, 2)), atol=1e-3)
    out = avg_pool_floor(x, 2)
    assert out.shape == (2, 2, 35, 3)  # floor(5 / 2) rows
    _same(out[0, 1, 3], x[0, 2:4, 6:8].mean(axis=(0, 1)))


# ---------------------------------------------------------------------------------------------
# Transformations and compilation reuse


def test_jit_through_features(variables, rgb, ref):
    fn = jax.jit(lambda v, x: sand_jax.features(v, x))
    _same(fn(variables, rgb), ref, atol=1e-5)


def test_grad_through_features(variables, rgb):
    """One compiled gradient, with respect to the image and the parameters."""

    def loss(params, x):
        return jnp.sum(sand_jax.features({**variables, "params": params}, x)[..., 0] ** 2)

    g_params, g = jax.grad(loss, argnums=(0, 1))(variables["params"], jnp.asarray(rgb))
    assert jax.tree.structure(g_params) == jax.tree.structure(variables["params"])
    assert np.any(np.asarray(g_params["final"]["kernel"]) != 0)
    assert g.shape == rgb.shape and g.dtype == jnp.float32
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    # A directional finite-difference check (float32: loose tolerance).
    d = np.random.default_rng(3).standard_normal(rgb.shape).astype(np.float32)
    eps = 1e-3
    fwd = lambda x: loss(variables["params"], x)  # noqa: E731 (same program as `ref`)
    fd = (fwd(rgb + eps * d) - fwd(rgb - eps * d)) / (2 * eps)
    np.testing.assert_allclose(float(fd), float(np.sum(g * d)), rtol=2e-2)


def test_no_retracing_for_same_shapes(variables, rgb, ref):
    before = _api._features._cache_size()
    for i in range(4):
        out = sand_jax.features(variables, rgb + 0.01 * i)
        out = sand_jax.features(variables, (rgb * 255).astype(np.uint8))  # converted: same program
    assert _api._features._cache_size() == before  # `ref` compiled this shape already
    assert out.shape == ref.shape

    @chex.assert_max_traces(n=1)
    def wrapped(v, x):
        return sand_jax.features(v, x)

    jitted = jax.jit(wrapped)
    for i in range(3):
        jitted(variables, rgb + 0.01 * i)
    chex.clear_trace_counter()


# ---------------------------------------------------------------------------------------------
# sample: bilinear interpolation


@pytest.fixture(scope="module")
def dense():
    """(H=3, W=4, C=2) with arbitrary values."""
    return np.random.default_rng(4).standard_normal((3, 4, 2)).astype(np.float32)


_bilinear = numpy_reference.bilinear


def test_sample_at_integers_is_exact(dense):
    h, w, _ = dense.shape
    pts = np.array([(x, y) for y in range(h) for x in range(w)], np.float32)
    out = np.asarray(sand_jax.sample(dense, pts))
    expect = np.stack([dense[y, x] for y in range(h) for x in range(w)])
    np.testing.assert_array_equal(out, expect)  # exactly, last row and column included


def test_sample_half_pixels(dense):
    out = np.asarray(sand_jax.sample(dense, np.array([[0.5, 0.5], [2.5, 1.5], [1.0, 0.5]], np.float32)))
    _same(out[0], dense[0:2, 0:2].mean(axis=(0, 1)))
    _same(out[1], dense[1:3, 2:4].mean(axis=(0, 1)))
    _same(out[2], 0.5 * (dense[0, 1] + dense[1, 1]))
    # An asymmetric point: weights 0.75 / 0.25 along x, 0.2 / 0.8 along y.
    _same(sand_jax.sample(dense, np.array([1.25, 1.8], np.float32)), _bilinear(dense, 1.25, 1.8))


def test_sample_linear_map_is_reproduced():
    yy, xx = np.mgrid[0:5, 0:6].astype(np.float32)
    lin = np.stack([3 * xx - 2 * yy + 1, xx * 0 + 7], axis=-1)  # bilinear interpolation is exact
    pts = np.random.default_rng(5).uniform([0, 0], [5, 4], (50, 2)).astype(np.float32)
    out = np.asarray(sand_jax.sample(lin, pts))
    _same(out[:, 0], 3 * pts[:, 0] - 2 * pts[:, 1] + 1, atol=1e-5)
    _same(out[:, 1], 7.0)


def test_sample_clamps_to_the_border(dense):
    h, w, _ = dense.shape
    pts = np.array([[-3.0, 1.0], [w + 5.0, h + 5.0], [1.5, -0.7], [-1, -1], [2.5, 10.0]], np.float32)
    out = np.asarray(sand_jax.sample(dense, pts))
    _same(out[0], dense[1, 0])
    _same(out[1], dense[h - 1, w - 1])
    _same(out[2], 0.5 * (dense[0, 1] + dense[0, 2]))
    _same(out[3], dense[0, 0])
    _same(out[4], 0.5 * (dense[h - 1, 2] + dense[h - 1, 3]))


def test_sample_one_pixel_and_one_row_maps():
    one = np.array([[[2.0, -1.0]]], np.float32)
    out = sand_jax.sample(one, np.array([[0.0, 0.0], [0.3, 0.7], [-2, 5]], np.float32))
    _same(out, np.tile(one[0, 0], (3, 1)))
    row = np.arange(5, dtype=np.float32).reshape(1, 5, 1)
    _same(sand_jax.sample(row, np.array([[2.5, 0.0], [3.0, 0.4], [4.0, 0.0]], np.float32))[:, 0],
          [2.5, 3.0, 4.0])


def test_sample_shapes_and_batches(dense):
    rng = np.random.default_rng(6)
    pts = rng.uniform(-1, 4, (5, 3, 2)).astype(np.float32)  # any leading shape
    out = np.asarray(sand_jax.sample(dense, pts))
    assert out.shape == (5, 3, 2) and out.dtype == np.float32
    for i in range(5):
        for j in range(3):
            _same(out[i, j], _bilinear(dense, *pts[i, j]))
    assert np.asarray(sand_jax.sample(dense, pts[0, 0])).shape == (2,)

    batch = np.stack([dense, -2 * dense])
    bpts = rng.uniform(0, 3, (2, 7, 2)).astype(np.float32)
    bout = np.asarray(sand_jax.sample(batch, bpts))
    assert bout.shape == (2, 7, 2)
    for b in range(2):
        for n in range(7):
            _same(bout[b, n], _bilinear(batch[b], *bpts[b, n]))
    assert sand_jax.sample(batch, rng.uniform(0, 3, (2, 4, 6, 2))).shape == (2, 4, 6, 2)


def test_sample_errors(dense):
    with pytest.raises(ValueError, match="last axis of 2"):
        sand_jax.sample(dense, np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="same B"):
        sand_jax.sample(np.stack([dense, dense]), np.zeros((3, 4, 2), np.float32))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        sand_jax.sample(dense[..., 0], np.zeros((4, 2), np.float32))


def test_sample_jit_and_grad(dense):
    pts = jnp.array([[1.25, 0.5], [2.0, 1.0]], jnp.float32)
    jitted = jax.jit(sand_jax.sample)
    _same(jitted(dense, pts), sand_jax.sample(dense, pts))
    g = jax.grad(lambda d: jnp.sum(sand_jax.sample(d, pts)[:, 0]))(jnp.asarray(dense))
    # d/d dense of a bilinear sample is its interpolation weights.
    expect = np.zeros_like(dense)
    expect[0, 1, 0] += 0.75 * 0.5
    expect[0, 2, 0] += 0.25 * 0.5
    expect[1, 1, 0] += 0.75 * 0.5
    expect[1, 2, 0] += 0.25 * 0.5
    expect[1, 2, 0] += 1.0
    _same(g, expect)


def test_normalize_groups_against_numpy():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4, 5, 7)).astype(np.float32)
    out = np.asarray(sand_jax.normalize_groups(d, (3, 4)))
    want = np.concatenate([d[..., :3] / np.linalg.norm(d[..., :3], axis=-1, keepdims=True),
                           d[..., 3:] / np.linalg.norm(d[..., 3:], axis=-1, keepdims=True)], -1)
    np.testing.assert_allclose(out, want, rtol=1e-5)
    with pytest.raises(ValueError, match="group_sizes"):
        sand_jax.normalize_groups(d, (3, 3))
