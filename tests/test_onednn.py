"""The oneDNN convolution custom calls (#18), against a NumPy float64 convolution."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax import _native
from sand_jax.nn import conv, onednn
from fake_compiler import copying_cxx

# The oneDNN wheels exist for x86-64 Linux only; there (CI included) the custom
# calls must build, so a broken build fails here instead of silently falling back.
ONEDNN_PLATFORM = platform.system() == "Linux" and platform.machine() == "x86_64"
pytestmark = pytest.mark.skipif(not ONEDNN_PLATFORM, reason="oneDNN wheels are x86-64 Linux only")
# On CPUs without AVX-512 (e.g. AMD Zen 2: AVX2 only) oneDNN 3.2 creates no bfloat16
# convolution; the custom calls must still build there, and the network falls back to XLA.
needs_bf16_isa = pytest.mark.skipif(
    ONEDNN_PLATFORM and onednn.build_problem() is None and onednn.unavailable() is not None,
    reason="this CPU has no oneDNN bfloat16 convolutions (AVX2 only)",
)


def np_conv(x, w, stride, dilation, padding):
    """NHWC x HWIO cross-correlation in float64, a plain loop over kernel taps."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    (pt, pb), (pl, pr) = padding
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    k = w.shape[0]
    span = dilation * (k - 1) + 1
    ho = (xp.shape[1] - span) // stride + 1
    wo = (xp.shape[2] - span) // stride + 1
    out = np.zeros((x.shape[0], ho, wo, w.shape[3]))
    for i in range(k):
        for j in range(k):
            patch = xp[:, i * dilation: i * dilation + stride * (ho - 1) + 1: stride,
                       j * dilation: j * dilation + stride * (wo - 1) + 1: stride]
            out += patch @ w[i, j]
    return out


def _bf16(a):
    return np.asarray(jnp.asarray(a, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32))


def test_custom_calls_build_and_load_here():
    assert onednn.build_problem() is None
    info = onednn.info()
    assert info["version"].startswith("3.")
    # unavailable() is None exactly where the instruction set has bfloat16 convolutions.
    isa = onednn._library().sand_onednn_effective_isa()
    assert (onednn.unavailable() is None) == onednn.bf16_isa(isa)


def test_bf16_isa_table():
    names = {v: k for k, v in onednn._ISA_NAMES.items()}
    assert not onednn.bf16_isa(names["avx2"]) and not onednn.bf16_isa(names["avx2_vnni"])
    assert onednn.bf16_isa(names["avx2_vnni_2"]) and onednn.bf16_isa(names["avx512_core"])
    assert onednn.bf16_isa(names["avx512_core_amx"]) and onednn.bf16_isa(names["avx512_core_bf16"])


@needs_bf16_isa
def test_hand_computed_case():
    # A 3x3 ones kernel over a 3x3 image of 1..9 with zero padding: each output is the sum of
    # its neighbourhood (centre 45, corner 1+2+4+5 = 12).
    x = jnp.arange(1, 10, dtype=jnp.float32).reshape(1, 3, 3, 1)
    w = jnp.ones((3, 3, 1, 1), jnp.float32)
    y = np.asarray(onednn.conv2d(x.astype(jnp.bfloat16), w).astype(jnp.float32))[0, :, :, 0]
    np.testing.assert_array_equal(y, [[12, 21, 16], [27, 45, 33], [24, 39, 28]])


CASES = [  # (k, stride, dilation, padding or None = PyTorch's)
    (3, 1, 1, None), (3, 2, 1, None), (3, 1, 2, None), (1, 1, 1, None), (1, 2, 1, None),
    (3, 1, 1, ((0, 2), (1, 0))), (3, 2, 1, ((1, 0), (0, 1))),
]


@needs_bf16_isa
@pytest.mark.parametrize("k,stride,dilation,padding", CASES)
def test_bf16_forward_and_gradients_match_numpy(k, stride, dilation, padding):
    k1, k2, k3 = jax.random.split(jax.random.key(k * 100 + stride * 10 + dilation), 3)
    x = jax.random.normal(k1, (2, 11, 14, 8)).astype(jnp.bfloat16)
    w = jax.random.normal(k2, (k, k, 8, 12)) * 0.3  # float32 master kernel
    pad = padding or ((dilation * (k - 1) // 2,) * 2,) * 2
    y = jax.jit(lambda x_, w_: onednn.conv2d(x_, w_, stride, dilation, padding))(x, w)
    ref = np_conv(x.astype(jnp.float32), _bf16(w), stride, dilation, pad)
    assert y.dtype == jnp.bfloat16 and y.shape == ref.shape
    # float32 accumulation rounded once to bfloat16: within half a bfloat16 ulp (2^-8 relative).
    np.testing.assert_allclose(np.asarray(y, np.float64), ref, rtol=2.0**-8, atol=1e-6)

    g = jax.random.normal(k3, y.shape).astype(jnp.bfloat16)
    dx, dw = jax.jit(jax.vjp(lambda x_, w_: onednn.conv2d(x_, w_, stride, dilation, padding), x, w)[1])(g)
    # The references: the transposes of the convolution, by finite sums in float64.
    gf, xf, wf = np.asarray(g, np.float64), np.asarray(x, np.float64), _bf16(w).astype(np.float64)
    jac_x = jax.jit(jax.vjp(lambda x_: jax.lax.conv_general_dilated(
        x_, jnp.asarray(wf, jnp.float32), (stride, stride), pad, rhs_dilation=(dilation, dilation),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest"), jnp.asarray(xf, jnp.float32))[1])
    (ref_dx,) = jac_x(jnp.asarray(gf, jnp.float32))
    # dw by NumPy directly: sum over pixels of x_patch (x) g.
    xp = np.pad(xf, ((0, 0), pad[0], pad[1], (0, 0)))
    ref_dw = np.zeros(w.shape)
    ho, wo = g.shape[1:3]
    for i in range(k):
        for j in range(k):
            patch = xp[:, i * dilation: i * dilation + stride * (ho - 1) + 1: stride,
                       j * dilation: j * dilation + stride * (wo - 1) + 1: stride]
            ref_dw[i, j] = np.einsum("bhwc,bhwo->co", patch, gf)
    assert dx.dtype == jnp.bfloat16 and dx.shape == x.shape
    assert dw.dtype == jnp.float32 and dw.shape == w.shape
    np.testing.assert_allclose(np.asarray(dx, np.float64), np.asarray(ref_dx, np.float64), rtol=2.0**-7,
                               atol=1e-2 * np.abs(ref_dx).max())
    # The weight gradient is never rounded to bfloat16: float32 accumulation order only.
    np.testing.assert_allclose(np.asarray(dw, np.float64), ref_dw, rtol=1e-4, atol=1e-4 * np.abs(ref_dw).max())


def test_float32_operands_and_vmap():
    x = jax.random.normal(jax.random.key(5), (3, 9, 10, 4))
    w = jax.random.normal(jax.random.key(6), (3, 3, 4, 5))
    y = onednn.conv2d(x, w)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y), np_conv(x, w, 1, 1, ((1, 1), (1, 1))), rtol=1e-4, atol=1e-4)
    # vmap over a leading axis: each slice convolved alone.
    yv = jax.vmap(lambda xi: onednn.conv2d(xi, w))(x[:, None])
    np.testing.assert_allclose(np.asarray(yv[:, 0]), np.asarray(y), rtol=1e-6, atol=1e-6)


def test_bad_shapes_and_dtypes_are_refused():
    with pytest.raises(ValueError, match="need x"):
        onednn.conv2d(jnp.zeros((4, 4, 3)), jnp.zeros((3, 3, 3, 2)))
    with pytest.raises(ValueError, match="need x"):
        onednn.conv2d(jnp.zeros((1, 4, 4, 3)), jnp.zeros((3, 3, 2, 2)))
    with pytest.raises(ValueError, match="float16"):
        onednn.conv2d(jnp.zeros((1, 4, 4, 3), jnp.float16), jnp.zeros((3, 3, 3, 2)))


def _hlo(variables, dtype, conv_impl=conv.DEFAULT_CONV_IMPL):
    x = jnp.zeros((1, 32, 48, 3))
    fn = jax.jit(lambda v, x_: sand_jax.apply_train(v, x_, dtype=dtype, conv_impl=conv_impl)[0])
    return fn.lower(variables, x).as_text()


@needs_bf16_isa
def test_bf16_network_runs_its_convolutions_in_onednn():
    variables = sand_jax.init(jax.random.key(0))
    assert "sand_onednn_conv_forward" in _hlo(variables, jnp.bfloat16)
    assert "sand_onednn_conv" not in _hlo(variables, jnp.float32, "custom")  # float32 'custom': XLA's


def test_missing_onednn_warns_and_keeps_xla(monkeypatch):
    monkeypatch.setattr(onednn, "unavailable", lambda: "oneDNN is not installed (test)")
    conv._warn_no_onednn.cache_clear()
    x = jnp.ones((1, 6, 6, 2), jnp.bfloat16)
    w = jnp.ones((3, 3, 2, 2), jnp.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        text = jax.jit(lambda a, b: conv.conv2d(a, b)).lower(x, w).as_text()
    assert "sand_onednn" not in text
    assert any("oneDNN is not installed (test)" in str(c.message) for c in caught)
    conv._warn_no_onednn.cache_clear()


def test_build_without_compiler_names_it(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", "no-such-compiler-xyz")
    monkeypatch.setenv("SAND_JAX_CACHE", str(tmp_path))
    with pytest.raises(onednn.OneDNNUnavailable, match="no-such-compiler-xyz"):
        onednn._build(onednn._onednn_prefix())
    assert list(tmp_path.iterdir()) == []  # nothing half-written left behind


def test_gpu_lowering_keeps_xla_bfloat16_convolutions():
    """The same traced bfloat16 program lowered for CUDA (cross-lowering needs no GPU) holds
    no oneDNN call: GPUs run XLA's native bfloat16 convolutions."""
    variables = sand_jax.init(jax.random.key(0))
    fn = jax.jit(lambda v, x_: sand_jax.apply_train(v, x_, dtype=jnp.bfloat16)[0])
    text = jax.export.export(fn, platforms=["cuda"])(variables, jnp.zeros((1, 32, 48, 3))).mlir_module()
    assert "sand_onednn" not in text
    assert "stablehlo.convolution" in text and "bf16" in text


@needs_bf16_isa
def test_float32_result_is_the_unrounded_accumulator():
    """out_dtype=float32 (what the network uses for bfloat16 compute): bfloat16 operands,
    the float32 sum not rounded to bfloat16, so it matches float64 far inside bf16's ulp."""
    x = jax.random.normal(jax.random.key(7), (2, 9, 11, 16)).astype(jnp.bfloat16)
    w = jax.random.normal(jax.random.key(8), (3, 3, 16, 8)) * 0.2
    y = onednn.conv2d(x, w, out_dtype=jnp.float32)
    assert y.dtype == jnp.float32
    ref = np_conv(x.astype(jnp.float32), _bf16(w), 1, 1, ((1, 1), (1, 1)))
    np.testing.assert_allclose(np.asarray(y, np.float64), ref, rtol=1e-5, atol=1e-5)
    g = jax.grad(lambda x_, w_: jnp.sum(onednn.conv2d(x_, w_, out_dtype=jnp.float32) ** 2), (0, 1))(x, w)
    assert g[0].dtype == jnp.bfloat16 and g[1].dtype == jnp.float32
    with pytest.raises(ValueError, match="out_dtype"):
        onednn.conv2d(x, w, out_dtype=jnp.float16)


# --- float32 (conv_impl='onednn', the library's default on CPUs) -------------------------------


def _np_grads(x, w, g, stride, dilation, pad):
    """dL/dx and dL/dw of L = sum(g * conv(x, w)) in float64: the transposes of the loop above."""
    x, w, g = (np.asarray(a, np.float64) for a in (x, w, g))
    k = w.shape[0]
    xp = np.pad(x, ((0, 0), pad[0], pad[1], (0, 0)))
    dxp, dw = np.zeros_like(xp), np.zeros_like(w)
    ho, wo = g.shape[1:3]
    for i in range(k):
        for j in range(k):
            rows = slice(i * dilation, i * dilation + stride * (ho - 1) + 1, stride)
            cols = slice(j * dilation, j * dilation + stride * (wo - 1) + 1, stride)
            dw[i, j] = np.einsum("bhwc,bhwo->co", xp[:, rows, cols], g)
            dxp[:, rows, cols] += g @ w[i, j].T
    (pt, _), (pl, _) = pad
    return dxp[:, pt:pt + x.shape[1], pl:pl + x.shape[2]], dw


@pytest.mark.parametrize("layout", sorted(onednn.LAYOUTS))
@pytest.mark.parametrize("k,stride,dilation,padding", CASES)
def test_float32_forward_and_gradients_match_numpy(k, stride, dilation, padding, layout):
    """Every activation layout policy (in place, blocked, blocked for the weight gradient only)
    gives the float32 convolution and both gradients of float64 NumPy; channel counts that are
    not multiples of oneDNN's blocks (3, 12) exercise the reorders' padding."""
    k1, k2, k3 = jax.random.split(jax.random.key(k * 100 + stride * 10 + dilation), 3)
    x = jax.random.normal(k1, (2, 11, 14, 3))
    w = jax.random.normal(k2, (k, k, 3, 12)) * 0.3
    pad = padding or ((dilation * (k - 1) // 2,) * 2,) * 2
    fn = lambda x_, w_: onednn.conv2d(x_, w_, stride, dilation, padding, layout=layout)  # noqa: E731
    y, vjp = jax.vjp(fn, x, w)
    np.testing.assert_allclose(np.asarray(y, np.float64), np_conv(x, w, stride, dilation, pad), rtol=1e-5, atol=1e-5)
    g = jax.random.normal(k3, y.shape)
    dx, dw = vjp(g)
    ref_dx, ref_dw = _np_grads(x, w, g, stride, dilation, pad)
    assert dx.dtype == dw.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(dx, np.float64), ref_dx, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dw, np.float64), ref_dw, rtol=1e-5, atol=1e-4)


def test_float32_layout_policy_and_bad_layout():
    # float32 reorders only around the weight gradient; bfloat16 stays in place (as measured).
    assert onednn.LAYOUTS[onednn.default_layout(jnp.float32)] == "nnb"
    assert onednn.LAYOUTS[onednn.default_layout(jnp.bfloat16)] == "nnn"
    with pytest.raises(ValueError, match="layout"):
        onednn.conv2d(jnp.zeros((1, 4, 4, 3)), jnp.zeros((3, 3, 3, 2)), layout="nchw")


def test_float32_conv_impl_onednn_lowers_to_custom_calls_and_equals_custom():
    x = jax.random.normal(jax.random.key(9), (1, 9, 12, 8))
    w = jax.random.normal(jax.random.key(10), (3, 3, 8, 8)) * 0.2
    loss = lambda impl: lambda x_, w_: jnp.sum(jnp.sin(conv.conv2d(x_, w_, 2, 1, impl=impl)))  # noqa: E731
    text = jax.jit(jax.grad(loss("onednn"), (0, 1))).lower(x, w).as_text()
    for target in onednn._TARGETS.values():
        assert target in text
    got = jax.grad(loss("onednn"), (0, 1))(x, w)
    want = jax.grad(loss("custom"), (0, 1))(x, w)
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_float32_onednn_without_the_build_keeps_xla_silently(monkeypatch):
    """Where the custom calls cannot be built, 'onednn' float32 is 'custom' (XLA's) with no
    warning: nothing is lost but speed, and float32 users did not ask for oneDNN."""
    monkeypatch.setattr(onednn, "build_problem", lambda: "oneDNN is not installed (test)")
    x, w = jnp.ones((1, 6, 6, 2)), jnp.ones((3, 3, 2, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        text = jax.jit(lambda a, b: conv.conv2d(a, b, impl="onednn")).lower(x, w).as_text()
    assert "sand_onednn" not in text and "convolution" in text


def test_float32_gpu_lowering_keeps_xla_convolutions():
    """The gradient of an 'onednn' convolution lowered for CUDA holds XLA's convolutions only."""
    fn = jax.jit(jax.grad(lambda x_, w_: jnp.sum(conv.conv2d(x_, w_, impl="onednn") ** 2), (0, 1)))
    text = jax.export.export(fn, platforms=["cuda"])(jnp.zeros((1, 8, 8, 4)), jnp.zeros((3, 3, 4, 4))).mlir_module()
    assert "sand_onednn" not in text and "stablehlo.convolution" in text


# The cache tests below build with tests/fake_compiler.py's copying compiler (no compile time).


def damaged_cache_env(tmp_path, good: str) -> dict[str, str]:
    """The environment of a process whose cache is ``tmp_path/cache`` and whose compiler copies
    ``good`` (a library built with the real compiler)."""
    cxx = copying_cxx(tmp_path)
    return {**os.environ, "CXX": str(cxx), "SAND_JAX_CACHE": str(tmp_path / "cache"),
            "SAND_TEST_GOOD_LIBRARY": good, "JAX_PLATFORMS": "cpu"}


def test_truncated_cached_library_is_rebuilt_with_a_warning_not_loaded(monkeypatch, tmp_path):
    """Issue 36 F4: a cached library truncated to 5000 bytes (a full disk) killed every later
    process with SIGBUS on loading; it must be found damaged (its manifest's size and SHA-256),
    rebuilt with a warning, and the float32 path give the right result."""
    good = onednn._build(onednn._onednn_prefix())  # the real build (cached)
    env = damaged_cache_env(tmp_path, str(good))
    for key in ("CXX", "SAND_JAX_CACHE", "SAND_TEST_GOOD_LIBRARY"):
        monkeypatch.setenv(key, env[key])
    path = onednn._build(onednn._onednn_prefix())
    assert path.parent == tmp_path / "cache" and _native.damage(path) is None
    whole = path.read_bytes()
    path.write_bytes(whole[:5000])
    assert _native.damage(path) == f"5000 bytes where the build wrote {len(whole)}"
    script = (
        "import numpy as np, jax, jax.numpy as jnp\n"
        "from sand_jax.nn import onednn\n"
        "x = jnp.arange(2 * 5 * 6 * 3, dtype=jnp.float32).reshape(2, 5, 6, 3) / 50\n"
        "w = jnp.ones((3, 3, 3, 4), jnp.float32) / 7\n"
        "y = onednn.conv2d(x, w)\n"
        "want = jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)),"
        " dimension_numbers=('NHWC', 'HWIO', 'NHWC'), precision='highest')\n"
        "np.testing.assert_allclose(np.asarray(y), np.asarray(want), rtol=1e-5, atol=1e-5)\n"
        "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")
    assert f"the cached library {path} is damaged (5000 bytes where the build wrote {len(whole)}); rebuilding it" \
        in proc.stderr
    assert path.read_bytes() == whole and _native.damage(path) is None


def test_library_without_or_with_a_wrong_manifest_is_rebuilt(monkeypatch, tmp_path):
    """The other damages (a flipped bit, a lost or unreadable manifest) are rebuilt too; an
    intact entry is loaded as it is, with no warning."""
    good = onednn._build(onednn._onednn_prefix())
    env = damaged_cache_env(tmp_path, str(good))
    for key in ("CXX", "SAND_JAX_CACHE", "SAND_TEST_GOOD_LIBRARY"):
        monkeypatch.setenv(key, env[key])
    path = onednn._build(onednn._onednn_prefix())
    whole = path.read_bytes()
    manifest = path.with_name(path.name + ".json")
    flipped = bytearray(whole)
    flipped[len(whole) // 2] ^= 1
    for damage, why in ((lambda: path.write_bytes(bytes(flipped)), "its SHA-256 differs from the build's"),
                        (manifest.unlink, "it has no manifest"),
                        (lambda: manifest.write_text("{"), "its manifest is unreadable")):
        damage()
        assert _native.damage(path) == why
        with pytest.warns(RuntimeWarning, match=why):
            assert onednn._build(onednn._onednn_prefix()) == path
        assert path.read_bytes() == whole and _native.damage(path) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert onednn._build(onednn._onednn_prefix()) == path
