"""The compiled SGM kernels (sand_jax/csrc/sgm.cc, sand_jax.sgm_cpu) against independent references.

The path recursion against the float64 loop transcription of tests/test_sgm.py: exactly equal
on integer costs (int16 and int32 path costs, 4 and 8 paths, both views, the right view read
sheared from the left volume, widths and disparity counts that are not whole vectors, D = 1),
within a stated float32 bound on float costs; the helpers (the cost, its check, the
"bilateral" and median filters, the left-right labels) against NumPy loops or OpenCV; the
bounds of issue 36 (S1 P1 > P2, S2 costs near the float range, S3 a fractional disparity
count) refused in one line; the lax.scan path where the kernel cannot be built; a damaged
cached library rebuilt, not loaded (F4).
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sgm import (
    _bilateral_reference,
    _gradients_reference,
    _sgm_reference,
    _volume,
)

from sand_jax import _native, sgm, sgm_cpu, stereo
from fake_compiler import copying_cxx

# On Linux (CI included) the kernels must build: a broken build fails here instead of silently
# falling back to the scan path.
pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="the kernels are built and tested on Linux")

# Integer penalties in every class (P1 / div, P1 / div / slant, P2 / div with div 1, 2, 4).
INT_KW = dict(p1=8.0, p2=32.0, tau=0.8, q1=2.0, q2=2.0, slant=2.0)


def _p(kw):
    return np.array([kw["p1"], kw["p2"], kw["tau"], kw["q1"], kw["q2"], kw["slant"]], np.float32)


def _case(seed, h, w, n, *, scale=40.0, view="left"):
    """Integer-valued costs (+inf where the left view's match leaves the image), two images,
    their per-direction gradients."""
    rng = np.random.default_rng(seed)
    cost = np.rint(_volume(rng, h, w, n) * scale)
    cost[np.isfinite(cost)] += scale  # non-negative
    g_ref, g_other = rng.normal(size=(h, w)), rng.normal(size=(h, w))
    return cost, g_ref, g_other


def _kernel(cost, g_ref, g_other, kw, *, directions, sign, shear=False, threads=2):
    dirs = sgm.DIRECTIONS[directions]
    gl = _gradients_reference(g_ref, dirs).astype(np.float32)
    gr = _gradients_reference(g_other, dirs).astype(np.float32)
    out, arg = sgm_cpu.paths(jnp.asarray(cost), jnp.asarray(gl), jnp.asarray(gr), jnp.asarray(_p(kw)),
                             directions=dirs, sign=sign, shear=shear, threads=threads)
    return np.asarray(out), np.asarray(arg)


def _as_int(cost, dtype):
    return np.where(np.isinf(cost), np.iinfo(dtype).max, cost).astype(dtype)


# ----------------------------------------------------------------------------- the paths


@pytest.mark.parametrize("dtype", [np.int16, np.int32, np.float32])
@pytest.mark.parametrize("directions", [4, 8])
@pytest.mark.parametrize("hwn", [(4, 11, 9), (3, 13, 17), (5, 7, 1)])
def test_integer_costs_equal_the_float64_recursion(dtype, directions, hwn):
    """Both views (the right one read sheared from the left volume), integer path costs of
    either width and integer-valued float32 costs: equal to the float64 loops, argmin too.
    Widths 7, 11, 13 and D = 1, 9, 17 are not whole vectors of 8 or 16 lanes."""
    h, w, n = hwn
    cost, g_ref, g_other = _case(directions * 100 + n, h, w, n)
    c = cost.astype(np.float32) if dtype == np.float32 else _as_int(cost, dtype)
    for sign, shear, volume in ((-1, False, cost), (1, True, stereo.right_view_cost(cost))):
        want = _sgm_reference(volume, g_ref, g_other, directions=directions, sign=sign, **INT_KW)
        got, arg = _kernel(c, g_ref, g_other, INT_KW, directions=directions, sign=sign, shear=shear)
        assert got.dtype == np.float32 and arg.dtype == np.int32
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(arg, np.argmin(want, axis=-1))


def test_one_thread_equals_two_and_the_right_view_volume_equals_the_shear():
    cost, g_ref, g_other = _case(5, 6, 19, 12)
    a = _kernel(cost.astype(np.float32), g_ref, g_other, INT_KW, directions=8, sign=1, shear=True, threads=1)
    b = _kernel(cost.astype(np.float32), g_ref, g_other, INT_KW, directions=8, sign=1, shear=True, threads=2)
    c = _kernel(stereo.right_view_cost(cost).astype(np.float32), g_ref, g_other, INT_KW, directions=8, sign=1)
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[1], y[1])


def test_public_aggregate_picks_an_exact_integer_plan():
    """Integer volumes (any integer dtype, its maximum marking an impossible level) through
    sgm.aggregate: int16 path costs where they fit, int32 where int16 would overflow, exact
    either way; non-integer penalties run in float32."""
    cost, g_ref, g_other = _case(7, 4, 10, 6)
    left, right = np.repeat(g_ref[..., None], 3, 2), np.repeat(g_other[..., None], 3, 2)
    p = _p(INT_KW)
    for scale, plan in ((1.0, np.int16), (4000.0, np.int32)):  # costs up to 80 and 320000
        c = np.where(np.isinf(cost), cost, cost * scale)
        assert sgm_cpu.integer_plan(int(np.max(c[np.isfinite(c)])), p, 4, adaptive=True) == plan
        ci = np.where(np.isinf(c), 0, c).astype(np.int64)
        ci[np.isinf(c)] = np.iinfo(np.int64).max
        got = sgm.aggregate(ci, reference_image=left, matched_image=right, directions=4, **INT_KW)
        want = _sgm_reference(c, sgm.standardized_gray(left), sgm.standardized_gray(right), directions=4,
                              sign=-1, **INT_KW)
        np.testing.assert_array_equal(got, want)
    assert sgm_cpu.integer_plan(80, np.array([2.3, 24.3, 0.08, 4, 2, 1.5], np.float32), 4, adaptive=True) is None
    assert sgm_cpu.integer_plan(2**31, p, 4, adaptive=True) is None  # no integer type holds it


def test_float_costs_within_the_float32_bound():
    """Random float costs in [-1, 1]: the kernel differs from the float64 recursion by float32
    rounding only: |error| <= 1e-6 (max |L| + 1) per step along the longest path (h + w steps;
    measured: ~1e-6 here)."""
    h, w, n = 9, 23, 13
    rng = np.random.default_rng(12)
    cost = _volume(rng, h, w, n)
    g_ref, g_other = rng.normal(size=(h, w)), rng.normal(size=(h, w))
    kw = dict(p1=0.3, p2=1.1, tau=0.8, q1=4.0, q2=2.0, slant=1.5)
    for directions in (4, 8):
        want = _sgm_reference(cost, g_ref, g_other, directions=directions, sign=-1, **kw)
        got, _ = _kernel(cost.astype(np.float32), g_ref, g_other, kw, directions=directions, sign=-1)
        finite = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(got), finite)
        bound = 1e-6 * (np.abs(want[finite]).max() + 1) * (h + w)
        assert np.abs(got[finite] - want[finite]).max() <= bound


def test_scan_path_where_the_kernel_is_missing_gives_the_same_result(monkeypatch):
    """The lax.scan path (GPUs, or CPUs without a compiler) on the same inputs: equal to the
    kernel on integer-valued costs (both exact), and what a CUDA lowering holds."""
    cost, g_ref, g_other = _case(13, 5, 12, 7)
    dirs = sgm.DIRECTIONS[4]
    gl = _gradients_reference(g_ref, dirs).astype(np.float32)
    gr = _gradients_reference(g_other, dirs).astype(np.float32)
    args = (jnp.asarray(cost, jnp.float32), jnp.asarray(gl), jnp.asarray(gr), jnp.asarray(_p(INT_KW)))
    static = dict(directions=dirs, sign=1, shear=True)
    # A new function each time: jit's trace cache would otherwise keep the first decision.
    fresh = lambda: jax.jit(lambda *a: sgm._aggregate_argmin_impl(*a, **static))  # noqa: E731
    kernel = fresh()(*args)
    assert "sand_sgm_paths" in fresh().lower(*args).as_text()
    cuda = jax.export.export(fresh(), platforms=["cuda"])(*args).mlir_module()
    assert "sand_sgm_paths" not in cuda and "stablehlo.while" in cuda
    monkeypatch.setattr(sgm_cpu, "build_problem", lambda: "no C++ compiler (test)")
    assert "sand_sgm_paths" not in fresh().lower(*args).as_text()
    scan = fresh()(*args)
    for a, b in zip(kernel, scan):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_default_pipeline_runs_both_views_in_the_kernel(monkeypatch):
    """sgm.match with the defaults (what eval.stereo's --method sgm runs) traces the kernel once
    per view (a shape no other test uses, so both are traced here) and its left view equals
    sgm.aggregate's."""
    calls = []
    real = sgm_cpu.paths
    monkeypatch.setattr(sgm_cpu, "paths", lambda *a, **k: calls.append(k["shear"]) or real(*a, **k))
    rng = np.random.default_rng(19)
    f1, f2 = rng.normal(size=(2, 7, 29, 4)).astype(np.float32)
    left, right = rng.uniform(size=(2, 7, 29))
    params = sgm.SGMParams(subpixel=False, median=0, blur_sigma=0.0)
    result = sgm.match(f1, f2, left, right, max_disparity=5, params=params)
    assert calls == [False, True]
    cost = sgm.sand_cost(f1, f2, max_disparity=5)
    cost /= np.float32(sgm.cost_contrast(cost))
    vol = sgm.aggregate(cost, reference_image=left, matched_image=right, slant=params.slant)
    np.testing.assert_array_equal(result.raw, np.argmin(vol, axis=-1))


# ------------------------------------------------------------------------ host-side helpers


def test_the_right_view_from_the_left_volume_is_the_argmin_of_its_diagonals():
    """right_disparity_from_left (C) against np.argmin of stereo.right_view_cost, on integer
    costs full of ties and with impossible (+inf) levels; match(right_view='left') runs one
    aggregation, and its outliers are lr_outliers of that right view."""
    from sand_jax import stereo

    rng = np.random.default_rng(16)
    for shape in ((3, 7, 4), (2, 5, 9), (4, 30, 16)):
        v = rng.integers(0, 4, shape).astype(np.float32)
        v[0, :3, 1:] = np.inf
        got = sgm.right_disparity_from_left(v)
        assert got.dtype == np.int32 and got.shape == shape[:2]
        np.testing.assert_array_equal(got, np.argmin(stereo.right_view_cost(v), axis=-1))
    f1, f2 = rng.normal(size=(2, 6, 23, 4)).astype(np.float32)
    left, right = rng.uniform(size=(2, 6, 23))
    params = sgm.SGMParams(right_view="left", subpixel=False, median=0, blur_sigma=0.0)
    result = sgm.match(f1, f2, left, right, max_disparity=5, params=params)
    cost = sgm.sand_cost(f1, f2, max_disparity=5)
    cost /= np.float32(sgm.cost_contrast(cost))
    vol = sgm.aggregate(cost, reference_image=left, matched_image=right, slant=params.slant)
    want = sgm.lr_outliers(np.argmin(vol, axis=-1), np.argmin(stereo.right_view_cost(vol), axis=-1), 5)
    np.testing.assert_array_equal(result.outliers, want)
    with pytest.raises(ValueError, match="right_view must be one of sgm, left"):
        sgm.SGMParams(right_view="both")


def test_normalize_groups_in_c_is_the_library_function():
    """sgm_cpu.normalize_groups (sand_cost's normalisation) against sand_jax.normalize_groups,
    with a zero group (it stays zero) and groups of unequal sizes."""
    from sand_jax import normalize_groups

    rng = np.random.default_rng(15)
    f = (rng.normal(size=(4, 9, 7)) * rng.uniform(0.01, 100, size=(4, 9, 1))).astype(np.float32)
    f[1, 2, :3] = 0
    for sizes in ((7,), (3, 4), (1, 2, 4)):
        got = sgm_cpu.normalize_groups(f, sizes)
        np.testing.assert_allclose(got, np.asarray(normalize_groups(f, sizes)), rtol=0, atol=3e-7)
    assert not sgm_cpu.normalize_groups(f, (3, 4))[1, 2, :3].any()
    np.testing.assert_allclose(np.linalg.norm(got[..., 3:], axis=-1), 1.0, atol=1e-6)


def test_dot_cost_and_check_cost_against_numpy():
    rng = np.random.default_rng(14)
    f1, f2 = rng.normal(size=(2, 5, 21, 6)).astype(np.float32)
    for n in (1, 7, 16, 30):  # 30 > W - 1: levels without any candidate
        got = sgm_cpu.dot_cost(f1, f2, n, 2)
        want = np.full((5, 21, n), np.inf)
        for d in range(min(n, 21)):
            want[:, d:, d] = -np.einsum("hwc,hwc->hw", f1[:, d:].astype(np.float64), f2[:, : 21 - d]) / 2
        np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
        np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=0, atol=1e-5)
        assert got.ctypes.data % sgm_cpu.ALIGN == 0
        # Raw maps normalised inside: the same values as normalising first.
        for sizes in ((6,), (2, 4), (5, 1)):
            n1, n2 = sgm_cpu.normalize_groups(f1, sizes), sgm_cpu.normalize_groups(f2, sizes)
            np.testing.assert_array_equal(sgm_cpu.dot_cost(f1, f2, n, len(sizes), group_sizes=sizes),
                                          sgm_cpu.dot_cost(n1, n2, n, len(sizes)))
    c = rng.normal(size=(3, 4, 5)).astype(np.float32)
    assert sgm_cpu.check_cost(c, 1e38) == (False, 0, False)
    c[0, 0] = np.inf
    c[1, 2, 3] = np.nan
    c[2, 3, 1] = 3e38
    assert sgm_cpu.check_cost(c, 1e38) == (True, 1, True)


def test_bilateral_in_c_within_float32_of_numpy_and_the_loop_reference():
    rng = np.random.default_rng(15)
    d = rng.uniform(0, 4, size=(13, 21))  # 21: a whole vector and a partial one per row
    d[3, 4] = np.nan  # counts nowhere; its own output is NaN, as in NumPy
    for sigma, t in ((1.0, 1.5), (2.0, 0.7)):
        kernel = sgm._bilateral_kernel(sigma)
        got = sgm_cpu.bilateral(d, kernel, t)
        np.testing.assert_allclose(got, sgm._bilateral_numpy(d.astype(np.float32).astype(np.float64), kernel, t),
                                   rtol=2e-6)
        ok = np.isfinite(d)
        want = _bilateral_reference(np.where(ok, d, 1e9), sigma, t)  # far from every value: never counted
        np.testing.assert_allclose(got[ok], want[ok], rtol=2e-6)
        assert np.isnan(got[3, 4])


def _numpy_only(monkeypatch):
    monkeypatch.setattr(sgm_cpu, "build_problem", lambda: "test: NumPy path")


def test_refinement_steps_in_c_equal_their_numpy_paths(monkeypatch):
    """lr_outliers, interpolate_outliers, subpixel and cost_contrast through the kernels against
    the same functions' NumPy code (itself held to loop transcriptions in tests/test_sgm.py),
    on a map large enough for both threads, with every label and border case present."""
    rng = np.random.default_rng(16)
    h, w, n = 23, 41, 9
    dl = rng.integers(0, n, size=(h, w)).astype(np.int32)
    dr = np.clip(dl + rng.integers(-2, 3, size=(h, w)), 0, n - 1).astype(np.int32)
    cost = rng.normal(size=(h, w, n)).astype(np.float32)
    cost[2, 3, :] = np.inf  # no finite cost: left out of the contrast
    cost[4, 5, 2] = np.inf  # a neighbour of the chosen level may be infinite
    cost[0, :, ::2] = np.nan
    cost[3, :, 1] = cost[3, :, 0] + 1e-7  # a nearly flat parabola
    fast = (sgm.lr_outliers(dl, dr, n), None, sgm.subpixel(dl, cost), sgm.cost_contrast(cost, stride=2))
    labels = fast[0]
    assert set(np.unique(labels)) == {0, 1, 2}
    d = dl.astype(np.float32)
    interp = sgm.interpolate_outliers(d, labels)
    _numpy_only(monkeypatch)
    np.testing.assert_array_equal(labels, sgm.lr_outliers(dl, dr, n))
    np.testing.assert_array_equal(interp, sgm.interpolate_outliers(d, labels))
    np.testing.assert_array_equal(fast[2], sgm.subpixel(dl, cost))
    assert fast[3] == sgm.cost_contrast(cost, stride=2)


def test_contrast_gaps_select_exact_order_statistics():
    """The bucketed selection of the contrast's medians against np.sort, with ties, constant
    pixels, a single outlier stretching the range and more than 256 levels."""
    rng = np.random.default_rng(17)
    for n in (2, 3, 9, 128, 300):
        cost = rng.integers(0, 5, size=(6, 7, n)).astype(np.float32)  # many ties
        cost[1] = rng.normal(size=(7, n))
        cost[2, :, 0] = 1e30  # every other value in the lowest bucket
        cost[3] = 2.5  # constant
        cost[4, :, : n // 2] = np.inf
        got = sgm_cpu.contrast_gaps(cost, 1)
        for y in range(6):
            for x in range(7):
                v = np.sort(cost[y, x][np.isfinite(cost[y, x])]).astype(np.float64)
                if len(v) < 2:
                    assert np.isnan(got[y, x])
                    continue
                k = len(v)
                assert got[y, x] == (v[(k - 1) // 2] + v[k // 2]) / 2 - v[0], (n, y, x)


# ------------------------------------------------------------- no compiler; a damaged cache



_SCRIPT = """
import sys, numpy as np
from sand_jax import sgm, sgm_cpu
cost = np.load(sys.argv[1])
print("problem:", sgm_cpu.build_problem())
np.save(sys.argv[2], sgm.aggregate(cost, p1=8.0, p2=32.0, directions=4))
"""


def _run(tmp_path, env, cost):
    np.save(tmp_path / "cost.npy", cost)
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path / "cost.npy"), str(tmp_path / "out.npy")],
                          env={**os.environ, "JAX_PLATFORMS": "cpu", **env}, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc, np.load(tmp_path / "out.npy")


def test_without_a_compiler_and_with_a_truncated_library(tmp_path):
    """A process with no compiler (CXX names none, an empty cache) keeps the scan path and the
    same result; one whose cached kernel was truncated to 5000 bytes (issue 36 F4) rebuilds it
    with a warning instead of mapping it. The rebuild's compiler stands in by copying the
    library this process built with the real one (no compile time)."""
    cost, _, _ = _case(18, 4, 9, 5)
    want = _sgm_reference(cost, np.zeros((4, 9)), np.zeros((4, 9)), p1=8.0, p2=32.0, tau=np.inf, q1=1.0,
                          q2=1.0, slant=1.0, directions=4, sign=-1)
    proc, got = _run(tmp_path, {"CXX": "no-such-compiler-xyz", "SAND_JAX_CACHE": str(tmp_path / "empty")},
                     cost.astype(np.float32))
    assert "problem: no C++ compiler ('no-such-compiler-xyz' not found)" in proc.stdout
    np.testing.assert_array_equal(got, want)

    good = sgm_cpu._build()
    cxx = copying_cxx(tmp_path)
    env = {"CXX": str(cxx), "SAND_JAX_CACHE": str(tmp_path / "cache"), "SAND_TEST_GOOD_LIBRARY": str(good)}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        path = sgm_cpu._build()  # the entry a later process will find
    whole = path.read_bytes()
    path.write_bytes(whole[:5000])
    proc, got = _run(tmp_path, env, cost.astype(np.float32))
    assert "problem: None" in proc.stdout
    assert f"{path} is damaged (5000 bytes where the build wrote {len(whole)}); rebuilding it" in proc.stderr
    np.testing.assert_array_equal(got, want)
    assert path.read_bytes() == whole and _native.damage(path) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sgm_cpu._build() == good  # this process's own entry untouched


def test_census_in_c_is_the_census_features_and_their_cost():
    """The census as bit masks (bit k = channel k of sgm.census_features) and the fused cost
    built from them (census alone, and beside descriptor groups) against the cost of the
    concatenated +-1 channels, to float32 rounding; radius 1..3."""
    import dataclasses

    rng = np.random.default_rng(18)
    h, w = 11, 29
    left = rng.uniform(size=(h, w, 3)).astype(np.float32)
    right = np.roll(left, -3, axis=1)
    f1 = rng.normal(size=(h, w, 6)).astype(np.float32)
    f2 = np.roll(f1, -3, axis=1)
    g1, g2 = sgm.standardized_gray(left), sgm.standardized_gray(right)
    for r in (1, 2, 3):
        bits = sgm_cpu.census_bits(g1, r)
        channels = sgm._census_of_gray(g1, r)
        unpacked = (bits[..., None] >> np.arange(channels.shape[-1], dtype=np.uint64)) & np.uint64(1)
        np.testing.assert_array_equal(np.where(unpacked == 1, 1.0, -1.0), channels)
        for cost in ("census", "sand+census"):
            p = dataclasses.replace(sgm.DEFAULT_PARAMS, cost=cost, census_radius=r)
            got = sgm._census_cost(f1, f2, g1, g2, 20, (2, 4), p)
            a, b, sizes = sgm._cost_features(f1, f2, g1, g2, (2, 4), p)
            want = sgm.sand_cost(a, b, max_disparity=20, group_sizes=sizes)
            np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
            np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=0, atol=3e-6)
    with pytest.raises(ValueError, match="radius must be in 1..3"):
        sgm_cpu.census_bits(g1, 4)


def test_the_kernels_refuse_what_they_cannot_take_in_one_line():
    """check_cost can divide only a volume it may write in place; dot_cost's census masks must
    be of the maps' size."""
    cost = np.ones((2, 3, 4), np.float64)
    with pytest.raises(ValueError, match="check_cost: divide_by needs a writeable C-contiguous float32 volume"):
        sgm_cpu.check_cost(cost, 1e30, divide_by=2.0)
    f = np.ones((2, 3, 4), np.float32)
    bits = np.zeros((2, 3), np.uint64)
    with pytest.raises(ValueError, match=r"dot_cost: census masks \(2, 2\) and \(2, 3\) must be the maps' \(2, 3\)"):
        sgm_cpu.dot_cost(f, f, 2, 2, group_sizes=(4,), census=(bits[:, :2], bits, 24))
