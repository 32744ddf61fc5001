"""The custom-VJP convolution (sand_jax.nn.conv) against autodiff of lax.conv_general_dilated, and
the network's conv_impl reaching every convolution it traces."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import sand_jax
from sand_jax.nn.conv import conv2d

# (kernel, stride, dilation, Ci, Co, H, W): every configuration the network uses, odd and
# even sizes (stride 2 floors), channel counts both ways for the 1x1 products.
CASES = [
    (3, 1, 1, 8, 16, 11, 14),
    (3, 2, 1, 3, 8, 13, 16),
    (3, 1, 2, 16, 8, 10, 13),
    (1, 1, 1, 16, 8, 7, 9),
    (1, 2, 1, 8, 16, 11, 10),
    (1, 2, 1, 16, 8, 10, 11),
]


def _ref(x, w, stride, dilation):
    k = w.shape[0]
    p = dilation * (k - 1) // 2
    return lax.conv_general_dilated(
        x, w, (stride, stride), ((p, p), (p, p)), rhs_dilation=(dilation, dilation),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=lax.Precision.HIGHEST,
    )


@pytest.mark.parametrize(("k", "s", "d", "ci", "co", "h", "w"), CASES,
                         ids=[f"k{c[0]}s{c[1]}d{c[2]}_{c[3]}to{c[4]}_{c[5]}x{c[6]}" for c in CASES])
def test_custom_vjp_matches_autodiff(k, s, d, ci, co, h, w):
    kx, kw, kg = jax.random.split(jax.random.key(k * 100 + s * 10 + d + ci), 3)
    x = jax.random.normal(kx, (2, h, w, ci), jnp.float32)
    wt = jax.random.normal(kw, (k, k, ci, co), jnp.float32)

    @jax.jit  # one compile per case: both formulations and both gradients
    def both(x, wt, key):
        out_ref, vjp_ref = jax.vjp(lambda a, b: _ref(a, b, s, d), x, wt)
        out, vjp = jax.vjp(lambda a, b: conv2d(a, b, s, d, impl="custom"), x, wt)
        g = jax.random.normal(key, out_ref.shape, jnp.float32)
        return out, out_ref, vjp(g), vjp_ref(g)

    out, out_ref, grads, grads_ref = both(x, wt, kg)
    np.testing.assert_allclose(np.asarray(out), np.asarray(out_ref), rtol=1e-5, atol=1e-4)
    for got, ref, name in zip(grads, grads_ref, ("dx", "dw")):
        scale = float(np.max(np.abs(np.asarray(ref))))
        err = float(np.max(np.abs(np.asarray(got) - np.asarray(ref))))
        assert got.shape == ref.shape and got.dtype == ref.dtype, name
        assert err <= 1e-5 * scale, f"{name}: max err {err:.3g}, scale {scale:.3g}"


def test_xla_impl_is_plain_conv():
    x = jax.random.normal(jax.random.key(0), (1, 9, 9, 4))
    w = jax.random.normal(jax.random.key(1), (3, 3, 4, 5))
    np.testing.assert_allclose(np.asarray(conv2d(x, w, impl="xla")), np.asarray(_ref(x, w, 1, 1)),
                               rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="impl"):
        conv2d(x, w, impl="nope")


def _traced(fn, *args) -> tuple[int, int]:
    """(custom-VJP convolutions, all convolutions) in the jaxpr of ``fn(*args)``."""
    text = str(jax.make_jaxpr(fn)(*args))
    return text.count("name=_conv_custom"), text.count("conv_general_dilated[")


def test_conv_impl_is_part_of_what_is_traced():
    # Traced only (no compile): shapes stand in for variables and images. Both impls in one
    # process, one after the other: the second is not served from the first's jit cache.
    variables = jax.eval_shape(lambda k: sand_jax.init(k, 3), jax.random.key(0))
    images = jax.ShapeDtypeStruct((1, 40, 48, 3), jnp.float32)
    for name, call in (("features", sand_jax.features), ("apply_train", sand_jax.apply_train)):
        custom, n_conv = _traced(lambda v, x: call(v, x, conv_impl="custom"), variables, images)
        xla, n_conv_xla = _traced(lambda v, x: call(v, x, conv_impl="xla"), variables, images)
        default, _ = _traced(lambda v, x: call(v, x), variables, images)
        assert n_conv == n_conv_xla > 50, name  # every convolution of the network, either way
        assert custom == default == n_conv and xla == 0, (name, custom, default, xla, n_conv)


def test_unknown_conv_impl_is_refused():
    variables = jax.eval_shape(lambda k: sand_jax.init(k, 3), jax.random.key(0))
    images = jnp.zeros((1, 16, 16, 3), jnp.float32)
    for call in (sand_jax.features, sand_jax.apply_train):
        with pytest.raises(ValueError, match="'nope'"):
            call(variables, images, conv_impl="nope")
