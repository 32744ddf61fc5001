"""Mixed precision (#18): bfloat16 compute with float32 variables, statistics and outputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax.nn import conv, precision
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@pytest.fixture(scope="module")
def variables():
    return sand_jax.init(jax.random.key(0))


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(a))


def test_bf16_features_are_float32_and_within_1e2_of_float32(variables):
    x = np.random.default_rng(0).random((1, 64, 96, 3), dtype=np.float32)
    fn = jax.jit(sand_jax.features, static_argnames="dtype", compiler_options=FAST_COMPILE)
    ref = fn(variables, x)
    got = fn(variables, x, dtype=jnp.bfloat16)
    assert got.dtype == jnp.float32 and got.shape == ref.shape
    # Measured 9.1e-3 at 96x128 (9.3e-3 for torch's autocast on the same network, 8.5e-3
    # on a trained one): the bound of the issue, 1e-2 relative (L2 over the whole map).
    assert _rel(ref, got) < 1e-2
    assert _rel(ref, got) > 1e-4  # bfloat16 really is used
    # The name spellings agree; the default is float32.
    np.testing.assert_array_equal(fn(variables, x, dtype="bfloat16"), got)
    np.testing.assert_array_equal(fn(variables, x, dtype="float32"), ref)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.int32, "fp8", None])
def test_other_compute_dtypes_are_refused(variables, dtype):
    with pytest.raises(ValueError, match="dtype must be one of"):
        sand_jax.features(variables, np.zeros((8, 8, 3), np.float32), dtype=dtype)
    with pytest.raises(ValueError, match="dtype must be one of"):
        sand_jax.apply_train(variables, jnp.zeros((1, 8, 8, 3)), dtype=dtype)


@pytest.mark.parametrize("k,stride,dilation", [(3, 1, 1), (3, 1, 2), (3, 2, 1), (1, 1, 1), (1, 2, 1)])
def test_bf16_conv_weight_gradient_is_float32_and_matches(k, stride, dilation):
    """Every weight-gradient formulation of sand_jax.nn.conv with a bfloat16 input and a float32
    kernel: the kernel gradient is float32 (accumulated there) and matches the float32 one
    within bfloat16's rounding of the operands; the input gradient is bfloat16."""
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    x = jax.random.normal(k1, (2, 13, 17, 8))
    w = jax.random.normal(k2, (k, k, 8, 16))
    pad = dilation * (k - 1) // 2
    g = jax.random.normal(k3, conv.conv2d(x, w, stride, dilation).shape)

    def loss(x_, w_):
        return jnp.sum(conv.conv2d(x_, w_, stride, dilation).astype(jnp.float32) * g)

    gx32, gw32 = jax.jit(jax.grad(loss, (0, 1)))(x, w)
    gx16, gw16 = jax.jit(jax.grad(loss, (0, 1)))(x.astype(jnp.bfloat16), w)
    assert gw16.dtype == jnp.float32 and gx16.dtype == jnp.bfloat16
    assert _rel(gw32, gw16) < 1e-2 and _rel(gx32, gx16) < 1e-2
    # The strided weight gradient written for mixed precision is XLA's own in float32.
    if stride > 1 and k > 1:
        _, vjp = jax.vjp(lambda w_: conv._fwd_conv(x, w_, stride, dilation, ((pad, pad),) * 2), w)
        got = conv._weight_grad_strided(x, g, w.shape, stride, dilation, ((pad, pad),) * 2)
        np.testing.assert_allclose(got, vjp(g)[0], rtol=1e-5, atol=1e-4)


def test_bf16_training_gradient_and_statistics(variables):
    """apply_train in bfloat16: dense maps, batch statistics and the parameter gradient are
    float32 and agree with float32's, as closely as the float32 gradient agrees with itself
    when the image moves by 1e-3 (the early layers' gradient of this random network is that
    sensitive: 26 % for the noise, 62 % for bfloat16, 0.4-1.2 % in the layers next to the
    output). Nothing underflows: no loss scaling is needed."""
    x = jnp.asarray(np.random.default_rng(2).random((2, 32, 48, 3), dtype=np.float32))
    noisy = x + 1e-3 * jax.random.normal(jax.random.key(5), x.shape)

    def loss(params, x, dtype):
        dense, stats = sand_jax.apply_train({**variables, "params": params}, x, dtype=dtype)
        return jnp.mean(dense**2), (dense, stats)

    fn = jax.jit(jax.grad(loss, has_aux=True), static_argnums=2, compiler_options=FAST_COMPILE)
    g32, (d32, s32) = fn(variables["params"], x, jnp.float32)
    gn, (_, sn) = fn(variables["params"], noisy, jnp.float32)
    g16, (d16, s16) = fn(variables["params"], x, jnp.bfloat16)
    assert d16.dtype == jnp.float32
    assert all(v.dtype == jnp.float32 for v in jax.tree.leaves((g16, s16)))
    assert _rel(d32, d16) < 2e-2
    flat = lambda g: np.concatenate([np.ravel(v) for v in jax.tree.leaves(g)])  # noqa: E731
    assert _rel(flat(g32), flat(g16)) < 4 * _rel(flat(g32), flat(gn))
    for name in ("final", "lastconv_1", "lastconv_0"):
        assert _rel(flat(g32[name]), flat(g16[name])) < 3e-2, name
    # No underflow: bfloat16 has float32's exponent range, so exact zeros appear only where
    # rounding flips a ReLU or ties the two values a 1x1 pyramid branch's batch norm sees at
    # this size (oneDNN's rounding leaves 64 of 3.3e6 entries zero in branch2's kernel; XLA's
    # none), never wholesale.
    assert np.count_nonzero(flat(g16) == 0) <= np.count_nonzero(flat(g32) == 0) + 1e-4 * flat(g16).size
    assert np.isfinite(flat(g16)).all()
    # The batch statistics are as sensitive (their running means are small differences).
    assert _rel(flat(s32), flat(s16)) < 4 * _rel(flat(s32), flat(sn))
    assert _rel(flat(s32["lastconv_0"]), flat(s16["lastconv_0"])) < 2e-2


def test_compiler_options_are_the_trainers_for_gradients():
    from train.step import cpu_compiler_options

    for hw in [(160, 160), (256, 512), (376, 1248)]:
        assert precision.compiler_options(hw, backend="cpu") == cpu_compiler_options(hw)
    assert precision.compiler_options((256, 512), backend="cpu") == precision.CPU_GRAD_COMPILER_OPTIONS
    assert precision.compiler_options((256, 512), gradient=False, backend="cpu") == {}
    assert precision.compiler_options((256, 512), backend="gpu") == {}


def test_step_network_dtype_follows_precision():
    from train.config import TrainConfig
    from train.step import network_dtype

    assert network_dtype(TrainConfig()) == jnp.float32
    assert network_dtype(TrainConfig(precision="bf16")) == jnp.bfloat16
