"""Semi-global matching and MC-CNN's refinement against loop transcriptions and hand-made cases.

The SGM recursion is checked exactly (float64, ``jax.enable_x64``) against a NumPy
transcription with explicit loops over directions, pixels and disparities, on volumes small
enough to compile in a second; the refinement steps against loop transcriptions of MC-CNN's
CUDA kernels and hand-computed cases.
"""

import dataclasses
import math

import chex
import jax
import numpy as np
import pytest

from sand_jax import sgm, stereo

# --------------------------------------------------------------------------- references


def _sgm_reference(cost, gray_ref, gray_other, *, p1, p2, tau, q1, q2, slant, directions, sign):
    """Hirschmueller's recursion with MC-CNN's penalties, in float64 loops."""
    cost = np.asarray(cost, np.float64)
    h, w, n = cost.shape
    dirs = sgm.DIRECTIONS[directions]
    total = np.zeros_like(cost)
    for dy, dx in dirs:
        path = np.zeros_like(cost)
        for y in (range(h) if dy >= 0 else range(h - 1, -1, -1)):
            for x in (range(w) if dx >= 0 else range(w - 1, -1, -1)):
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    path[y, x] = cost[y, x]
                    continue
                prev = path[py, px]
                m = prev.min()
                d1 = abs(float(gray_ref[y, x]) - float(gray_ref[py, px]))
                for d in range(n):
                    xm = x + sign * d
                    if 0 <= xm < w and 0 <= xm - dx < w:
                        d2 = abs(float(gray_other[y, xm]) - float(gray_other[py, xm - dx]))
                    else:
                        d2 = sgm.EDGE_GRADIENT
                    if d1 < tau and d2 < tau:
                        div = 1.0
                    elif d1 > tau and d2 > tau:
                        div = q1 * q2
                    else:
                        div = q1
                    pp1, pp2 = p1 / div, p2 / div
                    best = min(prev[d], m + pp2)
                    if d > 0:
                        best = min(best, prev[d - 1] + (pp1 / slant if dy == 1 else pp1))
                    if d < n - 1:
                        best = min(best, prev[d + 1] + (pp1 / slant if dy == -1 else pp1))
                    path[y, x, d] = cost[y, x, d] + best - m
        total = total + path
    return total / len(dirs)


def _gradients_reference(gray, dirs):
    h, w = gray.shape
    out = np.full((len(dirs), h, w), sgm.EDGE_GRADIENT)
    for k, (dy, dx) in enumerate(dirs):
        for y in range(h):
            for x in range(w):
                if 0 <= y - dy < h and 0 <= x - dx < w:
                    out[k, y, x] = abs(float(gray[y, x]) - float(gray[y - dy, x - dx]))
    return out


def _volume(rng, h, w, n, *, with_inf=True):
    cost = rng.uniform(-1, 1, size=(h, w, n))
    if with_inf:  # the left view's impossible disparities
        for d in range(n):
            cost[:, :d, d] = np.inf
    return cost


# ------------------------------------------------------------------------------- SGM


@pytest.mark.parametrize("directions,sign", [(4, -1), (8, 1)])
def test_recursion_is_exact_against_loops_in_float64(directions, sign):
    rng = np.random.default_rng(directions)
    h, w, n = 5, 7, 4
    cost = _volume(rng, h, w, n, with_inf=sign == -1)
    gray_ref = rng.normal(size=(h, w))
    gray_other = rng.normal(size=(h, w))
    kw = dict(p1=0.3, p2=1.1, tau=0.8, q1=4.0, q2=2.0, slant=1.5)
    want = _sgm_reference(cost, gray_ref, gray_other, directions=directions, sign=sign, **kw)
    dirs = sgm.DIRECTIONS[directions]
    gl, gr = _gradients_reference(gray_ref, dirs), _gradients_reference(gray_other, dirs)
    p = np.array([kw["p1"], kw["p2"], kw["tau"], kw["q1"], kw["q2"], kw["slant"]])
    with jax.enable_x64(True):
        got = np.asarray(sgm._aggregate(cost, gl, gr, p, directions=dirs, sign=sign))
    assert got.dtype == np.float64
    chex.assert_shape(got, (h, w, n))
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_array_equal(got, want)


def test_public_aggregate_float32_matches_the_reference():
    rng = np.random.default_rng(3)
    h, w, n = 6, 9, 5
    cost = _volume(rng, h, w, n)
    left = rng.uniform(size=(h, w, 3))
    right = rng.uniform(size=(h, w, 3))
    got = sgm.aggregate(cost, p1=0.2, p2=0.9, directions=4, reference_image=left, matched_image=right,
                        tau=0.5, q1=3.0, q2=2.0, slant=1.25)
    chex.assert_shape(got, (h, w, n))
    chex.assert_type(got, np.float32)
    want = _sgm_reference(cost, sgm.standardized_gray(left), sgm.standardized_gray(right), p1=0.2, p2=0.9,
                          tau=0.5, q1=3.0, q2=2.0, slant=1.25, directions=4, sign=-1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # Constant penalties without images: the reference with tau = inf.
    got = sgm.aggregate(cost, p1=0.2, p2=0.9, directions=8)
    want = _sgm_reference(cost, np.zeros((h, w)), np.zeros((h, w)), p1=0.2, p2=0.9, tau=math.inf,
                          q1=1.0, q2=1.0, slant=1.0, directions=8, sign=-1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


class HandComputedRow(chex.TestCase):
    """One row, costs [[0, 2], [0.1, 0], [0, 3]], P1 = 0.5, P2 = 2, four directions.

    Rightward path: [0, 2]; [0.1 + min(0, 2.5, 2), 0 + min(2, 0.5, 2)] = [0.1, 0.5];
    [0 + min(0.1, 1.0, 2.1) - 0.1, 3 + min(0.5, 0.6, 2.1) - 0.1] = [0, 3.4].
    Leftward: [0, 3]; [0.1, 0.5]; [0, 2 + 0.5 - 0.1] = [0, 2.4]. The vertical paths of a single
    row are path starts: C each. Mean of the four: [[0, 2.1], [0.1, 0.25], [0, 3.1]], so the
    middle pixel takes d = 0 where WTA takes d = 1.
    """

    @chex.variants(with_jit=True, without_jit=True)
    def test_one_row(self):
        cost = np.array([[[0.0, 2.0], [0.1, 0.0], [0.0, 3.0]]], np.float32)
        dirs = sgm.DIRECTIONS[4]
        zeros = np.zeros((4, 1, 3), np.float32)
        p = np.array([0.5, 2.0, np.inf, 1.0, 1.0, 1.0], np.float32)
        fn = self.variant(sgm._aggregate_impl, static_argnames=("directions", "sign"))
        got = np.asarray(fn(cost, zeros, zeros, p, directions=dirs, sign=-1))
        np.testing.assert_allclose(got, [[[0.0, 2.1], [0.1, 0.25], [0.0, 3.1]]], atol=1e-6)
        np.testing.assert_array_equal(np.argmin(got, -1), [[0, 0, 0]])
        np.testing.assert_array_equal(np.argmin(cost, -1), [[0, 1, 0]])


def test_a_jump_of_two_levels_costs_p2():
    # One rightward path: costs favour d = 0 then d = 2. From [0, 5, 5], d = 2 costs
    # min(prev[2] = 5, prev[1] + P1 = 5.5, min + P2 = 1.5) = 1.5, d = 1 min(5, 0 + P1, 1.5) = 0.5.
    cost = np.array([[[0.0, 5.0, 5.0], [5.0, 5.0, 0.0]]])
    with jax.enable_x64(True):
        dirs = ((0, 1),)
        zeros = np.zeros((1, 1, 2))
        got = np.asarray(sgm._aggregate(cost, zeros, zeros, np.array([0.5, 1.5, np.inf, 1, 1, 1.0]),
                                        directions=dirs, sign=-1))
    np.testing.assert_array_equal(got[0, 1], [5.0 + 0.0, 5.0 + 0.5, 0.0 + 1.5])


def test_no_retrace_for_new_penalties_and_trace_counts():
    rng = np.random.default_rng(4)
    cost = _volume(rng, 4, 6, 3).astype(np.float32)
    dirs = sgm.DIRECTIONS[4]
    zeros = np.zeros((4, 4, 6), np.float32)
    counted = jax.jit(chex.assert_max_traces(sgm._aggregate_impl, n=1), static_argnames=("directions", "sign"))
    for p1 in (0.1, 0.7, 1.3):
        counted(cost, zeros, zeros, np.array([p1, 2.0, 0.5, 4, 2, 1.5], np.float32), directions=dirs, sign=-1)
    before = sgm._aggregate._cache_size()
    sgm.aggregate(cost, p1=0.1, p2=1.0)
    sgm.aggregate(cost, p1=0.9, p2=3.0)
    assert sgm._aggregate._cache_size() <= before + 1


def test_aggregate_input_errors():
    good = np.zeros((2, 3, 2), np.float32)
    with pytest.raises(ValueError, match=r"\(H, W, D\)"):
        sgm.aggregate(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sgm.aggregate(np.full((2, 3, 2), np.nan))
    bad = good.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="finite cost"):
        sgm.aggregate(bad)
    with pytest.raises(ValueError, match="4 or 8"):
        sgm.aggregate(good, directions=6)
    with pytest.raises(ValueError, match="both"):
        sgm.aggregate(good, reference_image=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="do not match"):
        sgm.aggregate(good, reference_image=np.zeros((2, 4)), matched_image=np.zeros((2, 4)))
    with pytest.raises(ValueError, match="p1"):
        sgm.aggregate(good, p1=-1.0)
    with pytest.raises(ValueError, match="directions"):
        sgm.SGMParams(directions=3)


def test_path_gradient_and_standardized_gray():
    rng = np.random.default_rng(5)
    g = rng.normal(size=(4, 5)).astype(np.float32)
    for dy, dx in sgm.DIRECTIONS[8]:
        np.testing.assert_allclose(sgm.path_gradient(g, dy, dx), _gradients_reference(g, ((dy, dx),))[0], rtol=1e-6)
    image = rng.uniform(size=(4, 5, 3))
    s = sgm.standardized_gray(image)
    y = image @ [0.299, 0.587, 0.114]
    np.testing.assert_allclose(s, (y - y.mean()) / y.std(), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(sgm.standardized_gray(np.ones((3, 3))), 0.0)


# ------------------------------------------------------------------------------- costs


def test_sand_cost_is_the_negative_mean_group_cosine():
    rng = np.random.default_rng(6)
    f1 = rng.normal(size=(3, 6, 5)).astype(np.float32)
    f2 = rng.normal(size=(3, 6, 5)).astype(np.float32)
    sizes = (2, 3)
    got = sgm.sand_cost(f1, f2, max_disparity=4, group_sizes=sizes)
    chex.assert_shape(got, (3, 6, 4))
    for y in range(3):
        for x in range(6):
            for d in range(4):
                if x - d < 0:
                    assert got[y, x, d] == np.inf
                    continue
                cos = [np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)
                       for a, b in ((f1[y, x, :2], f2[y, x - d, :2]), (f1[y, x, 2:], f2[y, x - d, 2:]))]
                assert got[y, x, d] == pytest.approx(-np.mean(cos), abs=1e-5)


def test_cost_contrast_is_the_median_gap_between_best_and_median_cost():
    # Pixel costs (d = 0, 1, 2): [0, 1, 3] (median - min 1), [2, 2, 8] (0), [5, inf, 1] (its two
    # finite costs: median 3, min 1: 2), [inf, inf, 4] (one finite cost: skipped). Median of 1, 0, 2: 1.
    cost = np.array([[[0, 1, 3], [2, 2, 8]], [[5, np.inf, 1], [np.inf, np.inf, 4]]], np.float32)
    assert sgm.cost_contrast(cost, stride=1) == pytest.approx(1.0)
    assert sgm.cost_contrast(cost * 0.01, stride=1) == pytest.approx(0.01)
    assert sgm.cost_contrast(np.ones((2, 2, 3)), stride=1) == 1.0  # constant: no rescaling


def test_right_view_cost_is_the_sheared_left_volume():
    rng = np.random.default_rng(7)
    f1 = rng.normal(size=(2, 7, 3)).astype(np.float32)
    f2 = rng.normal(size=(2, 7, 3)).astype(np.float32)
    right = stereo.right_view_cost(stereo.cost_volume(f1, f2, 4))
    for y in range(2):
        for x in range(7):
            for d in range(4):
                want = np.linalg.norm(f2[y, x] - f1[y, x + d]) if x + d < 7 else np.inf
                assert right[y, x, d] == pytest.approx(want, rel=1e-5)


# ---------------------------------------------------------------------- cross-based aggregation


def _cross_reference(g, distance, intensity):
    """A transcription of adcensus.cu's ``cross`` kernel."""
    h, w = g.shape
    out = np.zeros((4, h, w), np.int64)
    for k, (dx, dy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        for y in range(h):
            for x in range(w):
                xx, yy = x + dx, y + dy
                while True:
                    if xx < 0 or xx >= w or yy < 0 or yy >= h:
                        break
                    dist = max(abs(xx - x), abs(yy - y))
                    if dist != 1:
                        if abs(g[y, x] - g[yy, xx]) >= intensity:
                            break
                        if dist >= distance:
                            break
                    xx, yy = xx + dx, yy + dy
                out[k, y, x] = xx if k <= 1 else yy
    return out


def _cbca_reference(vol, c0, c1, direction):
    """A transcription of adcensus.cu's ``cbca`` kernel (``direction`` -1: the left view)."""
    h, w, n = vol.shape
    out = vol.astype(np.float64).copy()
    for d in range(n):
        for y in range(h):
            for x in range(w):
                xm = x + d * direction
                if xm < 0 or xm >= w:
                    continue
                total, cnt = 0.0, 0
                ys = max(c0[2, y, x], c1[2, y, xm])
                yt = min(c0[3, y, x], c1[3, y, xm])
                for yy in range(ys + 1, yt):
                    xs = max(c0[0, yy, x], c1[0, yy, xm] - d * direction)
                    xt = min(c0[1, yy, x], c1[1, yy, xm] - d * direction)
                    for xx in range(xs + 1, xt):
                        assert np.isfinite(vol[yy, xx, d])
                        total += vol[yy, xx, d]
                        cnt += 1
                out[y, x, d] = total / cnt
    return out


def test_cross_arms_and_cbca_against_the_kernels():
    rng = np.random.default_rng(8)
    h, w, n = 7, 9, 3
    g0 = np.round(rng.uniform(size=(h, w)) * 3) / 3  # flat patches, so that arms grow
    g1 = np.round(rng.uniform(size=(h, w)) * 3) / 3
    for distance in (1, 3, 5):
        np.testing.assert_array_equal(sgm.cross_arms(g0, distance=distance, intensity=0.2),
                                      _cross_reference(g0, distance, 0.2))
    c0 = sgm.cross_arms(g0, distance=4, intensity=0.2)
    c1 = sgm.cross_arms(g1, distance=4, intensity=0.2)
    vol = _volume(rng, h, w, n).astype(np.float32)
    np.testing.assert_allclose(sgm.cbca(vol, c0, c1, view="left"), _cbca_reference(vol, c0, c1, -1), rtol=1e-5)
    right = stereo.right_view_cost(np.where(np.isinf(vol), 0.0, vol))
    np.testing.assert_allclose(sgm.cbca(right, c1, c0, view="right"), _cbca_reference(right, c1, c0, 1), rtol=1e-5)


def test_cbca_averages_a_flat_cross():
    # One flat image: arms reach L1 - 1 px (and the border); every voxel averages its window.
    vol = np.arange(5 * 5, dtype=np.float32).reshape(5, 5, 1)
    arms = sgm.cross_arms(np.zeros((5, 5)), distance=2, intensity=1.0)  # 3 x 3 crosses
    out = sgm.cbca(vol, arms, arms)
    assert out[2, 2, 0] == pytest.approx(vol[1:4, 1:4, 0].mean())
    assert out[0, 0, 0] == pytest.approx(vol[0:2, 0:2, 0].mean())


# --------------------------------------------------------------------- left-right check


def _outliers_reference(d0, d1, n):
    h, w = d0.shape
    out = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            d = int(d0[y, x])
            if x - d < 0:
                out[y, x] = 1
            elif abs(d0[y, x] - d1[y, x - d]) < 1.1:
                out[y, x] = 0
            else:
                out[y, x] = 1
                for dd in range(n):
                    if x - dd >= 0 and abs(dd - d1[y, x - dd]) < 1.1:
                        out[y, x] = 2
                        break
    return out


def test_lr_outliers_hand_case_and_reference():
    # Right view sees d = 2 everywhere; left: consistent 2s, a 5 with no consistent level
    # (the right map would need 5 at x - 5; 2 is consistent at x - 2 though: mismatch), and a
    # pixel at x = 1 with d = 2 (x - d < 0: occlusion).
    right = np.full((1, 8), 2.0)
    left = np.array([[0.0, 2.0, 2.0, 2.0, 2.0, 2.0, 5.0, 2.0]])
    got = sgm.lr_outliers(left, right, 6)
    np.testing.assert_array_equal(got, [[1, 1, 0, 0, 0, 0, 2, 0]])
    # (x = 0: d = 0 needs right(0) = 0 within 1.1; 2 is not; no level d' <= 0 is consistent.)
    rng = np.random.default_rng(9)
    d0 = rng.integers(0, 4, size=(5, 9)).astype(np.float32)
    d1 = rng.integers(0, 4, size=(5, 9)).astype(np.float32)
    np.testing.assert_array_equal(sgm.lr_outliers(d0, d1, 4), _outliers_reference(d0, d1, 4))


def test_interpolation_of_occlusions_takes_the_left_background():
    d = np.array([[5, 5, 9, 9, 2, 2], [0, 3, 3, 3, 3, 3], [1, 1, 1, 1, 1, 1]], np.float32)
    o = np.array([[0, 0, 1, 1, 0, 0], [1, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1]], np.uint8)
    got = sgm.interpolate_outliers(d, o)
    np.testing.assert_array_equal(got[0], [5, 5, 5, 5, 2, 2])
    np.testing.assert_array_equal(got[1], [3, 3, 3, 3, 3, 3])  # nothing on the left: from the right
    np.testing.assert_array_equal(got[2], d[2])  # no match in the row: unchanged


def test_interpolation_of_mismatches_is_the_median_of_16_directions():
    d = np.full((5, 5), 4.0, np.float32)
    d[2, 1] = d[2, 3] = 9.0
    o = np.zeros((5, 5), np.uint8)
    o[2, 2] = 2
    d[2, 2] = 0.0
    # (-1, 0) and (-1, -0.5) reach (1, 2); (1, 0) and (1, -0.5) reach (3, 2) (round(1.5) = 2):
    # 4 nines among 16, median 4.
    assert sgm.interpolate_outliers(d, o)[2, 2] == 4.0
    # A mismatched column between a left half of 1s and a right half of 7s: the 7 directions
    # with dx < 0 reach the 1s (the half-steps after two steps), the 7 with dx > 0 the 7s
    # (0.5 rounds to 1), the two vertical walks leave the image; upper median of 14: 7.
    d = np.where(np.arange(5)[None, :] < 2, 1.0, 7.0).repeat(5, 0).astype(np.float32)
    o = np.zeros((5, 5), np.uint8)
    o[:, 2] = 2
    assert sgm.interpolate_outliers(d, o)[2, 2] == 7.0


def _interpolation_reference(d0, outlier):
    """Transcriptions of adcensus.cu's ``interpolate_occlusion`` then ``interpolate_mismatch``."""
    h, w = d0.shape
    occ = d0.astype(np.float64).copy()
    for y in range(h):
        for x in range(w):
            if outlier[y, x] != 1:
                continue
            dx = 0
            while x + dx >= 0 and outlier[y, x + dx] != 0:
                dx -= 1
            if x + dx < 0:
                dx = 0
                while x + dx < w and outlier[y, x + dx] != 0:
                    dx += 1
            occ[y, x] = d0[y, x + dx] if x + dx < w else d0[y, x]
    out = occ.copy()
    cuda_round = lambda v: int(math.floor(v + 0.5)) if v >= 0 else int(math.ceil(v - 0.5))  # noqa: E731
    for y in range(h):
        for x in range(w):
            if outlier[y, x] != 2:
                continue
            vals = []
            for dx, dy in sgm._MISMATCH_DIRECTIONS:
                xx, yy = float(x), float(y)
                xi, yi = cuda_round(xx), cuda_round(yy)
                while 0 <= yi < h and 0 <= xi < w and outlier[yi, xi] == 2:
                    xx, yy = xx + dx, yy + dy
                    xi, yi = cuda_round(xx), cuda_round(yy)
                if 0 <= yi < h and 0 <= xi < w:
                    vals.append(occ[yi, xi])
            if vals:
                out[y, x] = sorted(vals)[len(vals) // 2]
    return out


def test_interpolation_against_the_kernels():
    rng = np.random.default_rng(13)
    d = rng.integers(0, 9, size=(9, 11)).astype(np.float32)
    o = rng.choice([0, 1, 2], p=[0.5, 0.2, 0.3], size=d.shape).astype(np.uint8)
    np.testing.assert_array_equal(sgm.interpolate_outliers(d, o), _interpolation_reference(d, o))


# --------------------------------------------------------------- subpixel and filters


def test_subpixel_parabola():
    # (d - 1.3)^2 sampled at 0, 1, 2: the parabola's vertex is exact.
    cost = ((np.arange(4) - 1.3) ** 2).reshape(1, 1, 4).astype(np.float32)
    assert sgm.subpixel(np.array([[1]]), cost)[0, 0] == pytest.approx(1.3, abs=1e-5)
    # costs 3, 1, 2: d = 1 - (2 - 3) / (2 (2 + 3 - 2)) = 1 + 1/6
    cost = np.array([[[3.0, 1.0, 2.0]]], np.float32)
    assert sgm.subpixel(np.array([[1]]), cost)[0, 0] == pytest.approx(1 + 1 / 6, abs=1e-6)
    # the ends, an infinite neighbour and a non-convex triple keep the integer
    cost = np.array([[[np.inf, 1.0, 2.0, 0.5, 3.0]]], np.float32)
    np.testing.assert_array_equal(sgm.subpixel(np.array([[1]]), cost), [[1.0]])
    np.testing.assert_array_equal(sgm.subpixel(np.array([[4]]), cost), [[4.0]])
    np.testing.assert_array_equal(sgm.subpixel(np.array([[2]]), cost), [[2.0]])  # 1, 2, 0.5: concave
    # an interpolated (non-minimal) level is clipped to one pixel: costs 0, 1, 2.5 around d = 3
    # give a step of (2.5 - 0) / (2 (2.5 + 0 - 2)) = 2.5, clipped to 1: 3 - 1
    cost = np.array([[[0.0, 0.0, 0.0, 1.0, 2.5]]], np.float32)
    assert sgm.subpixel(np.array([[3]]), cost)[0, 0] == pytest.approx(2.0)


def _median_reference(d, size):
    h, w = d.shape
    r = size // 2
    out = np.zeros_like(d)
    for y in range(h):
        for x in range(w):
            v = np.sort(d[max(0, y - r): y + r + 1, max(0, x - r): x + r + 1].ravel())
            out[y, x] = v[len(v) // 2]
    return out


def test_median_filter():
    d = np.array([[1, 2, 3], [4, 100, 6], [7, 8, 9]], np.float32)
    got = sgm.median_filter(d, 3)
    assert got[1, 1] == 6.0  # sorted [1 2 3 4 6 7 8 9 100][4]
    assert got[0, 0] == 4.0  # [1 2 4 100]: the upper of the two middle values
    rng = np.random.default_rng(10)
    d = rng.normal(size=(6, 7)).astype(np.float32)
    np.testing.assert_array_equal(sgm.median_filter(d, 5), _median_reference(d, 5))


def _bilateral_reference(d, sigma, t):
    h, w = d.shape
    r = math.ceil(3 * sigma)
    out = np.zeros_like(d, dtype=np.float64)
    for y in range(h):
        for x in range(w):
            s = c = 0.0
            for yy in range(y - r, y + r + 1):
                for xx in range(x - r, x + r + 1):
                    if 0 <= yy < h and 0 <= xx < w and abs(d[yy, xx] - d[y, x]) < t:
                        k = math.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
                        s += d[yy, xx] * k
                        c += k
            out[y, x] = s / c
    return out


def test_bilateral_filter():
    step = np.where(np.arange(8)[None, :] < 4, 1.0, 5.0).repeat(4, 0)
    np.testing.assert_allclose(sgm.bilateral_filter(step, sigma=2.0, threshold=2.0), step)  # edges kept
    rng = np.random.default_rng(11)
    d = rng.uniform(0, 3, size=(5, 6))
    np.testing.assert_allclose(sgm.bilateral_filter(d, sigma=1.0, threshold=1.0),
                               _bilateral_reference(d, 1.0, 1.0), rtol=1e-5)


def test_median_filter_with_opencv_inside_equals_the_loop_reference():
    rng = np.random.default_rng(16)
    d = rng.integers(0, 9, size=(17, 23)).astype(np.float32)  # ties, as disparities have
    for size in (3, 5, 7):  # 7: all NumPy (OpenCV's float32 median stops at 5)
        np.testing.assert_array_equal(sgm.median_filter(d, size), _median_reference(d, size))
    d[4, 5] = np.inf  # not finite: NumPy throughout (it is outside for the count, as before)
    np.testing.assert_array_equal(sgm.median_filter(d, 5), sgm._median_numpy(d, 5))


def test_lr_outliers_fast_path_and_fallback_against_the_loops():
    rng = np.random.default_rng(17)
    d0 = rng.integers(0, 12, size=(4, 15)).astype(np.float32)
    d1 = rng.integers(0, 14, size=(4, 15)).astype(np.float32)  # also levels >= D = 10
    np.testing.assert_array_equal(sgm.lr_outliers(d0, d1, 10), _outliers_reference(d0, d1, 10))
    d1f = d1 + rng.uniform(-0.3, 0.3, size=d1.shape)  # not integers: the D-pass loop
    np.testing.assert_array_equal(sgm.lr_outliers(d0, d1f, 10), _outliers_reference(d0, d1f, 10))


# ------------------------------------------------------------------ bounds (issue 36 S1-S3)


def test_p1_above_p2_is_refused_in_one_line():
    cost = np.zeros((2, 3, 2), np.float32)
    with pytest.raises(ValueError, match=r"^aggregate: p1 must be <= p2 .*got p1 50, p2 1$"):
        sgm.aggregate(cost, p1=50, p2=1)
    with pytest.raises(ValueError, match=r"^SGMParams: p1 must be <= p2"):
        sgm.SGMParams(p1=50.0, p2=1.0)
    with pytest.raises(ValueError, match=r"p1 and p2 must lie in \[0, 1e\+37\]"):
        sgm.aggregate(cost, p1=1, p2=1e38)
    sgm.aggregate(cost, p1=2, p2=2)  # equal is allowed
    from eval import stereo as eval_stereo  # the command's options, refused before anything runs
    args = eval_stereo.build_parser().parse_args(["random:8", "--sgm-p1", "50", "--sgm-p2", "1"])
    with pytest.raises(eval_stereo.common.EvalError, match="p1 must be <= p2"):
        eval_stereo.sgm_params(args)


def test_costs_near_the_float_range_keep_the_right_argmin():
    """S2: finite costs up to COST_BOUND sum without overflow (each path scaled by 1 / paths
    before the sum) and keep the float64 recursion's argmin; beyond it they are refused."""
    cost = np.array([[[9e37, 8e37], [9e37, 8e37], [9e37, 8e37]]], np.float32)
    want = _sgm_reference(cost, np.zeros((1, 3)), np.zeros((1, 3)), p1=1.0, p2=2.0, tau=np.inf, q1=1.0,
                          q2=1.0, slant=1.0, directions=4, sign=-1)
    got = sgm.aggregate(cost, p1=1.0, p2=2.0)
    assert np.isfinite(got).all()
    np.testing.assert_array_equal(np.argmin(got, -1), np.argmin(want, -1))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    for bad in (np.float32(3e38), 1e39):
        with pytest.raises(ValueError, match=r"^aggregate: finite costs must lie within \+-1e\+38"):
            sgm.aggregate(np.full((1, 2, 2), bad), p1=1.0, p2=2.0)


def test_fractional_disparity_counts_are_refused():
    """S3: max_disparity = 2.5 was cut to 2 levels; 2.0 and True are refused too."""
    f = np.ones((2, 5, 4), np.float32)
    for bad in (2.5, 2.0, True, 0):
        with pytest.raises(ValueError, match=r"^sand_cost: max_disparity must be"):
            sgm.sand_cost(f, f, max_disparity=bad)
    img = np.zeros((2, 5))
    with pytest.raises(ValueError, match="max_disparity"):
        sgm.match(f, f, img, img, max_disparity=2.5)
    assert sgm.sand_cost(f, f, max_disparity=np.int64(3)).shape == (2, 5, 3)


# ----------------------------------------------------------------------------- pipeline


def test_pipeline_recovers_a_shifted_pair_and_beats_wta_on_noise():
    rng = np.random.default_rng(12)
    h, w, shift = 16, 40, 3
    texture = rng.uniform(size=(h, w + shift, 3)).astype(np.float32)
    right = texture[:, :w]
    left = texture[:, :w].copy()
    left[:, shift:] = right[:, : w - shift]  # left(x) = right(x - 3)
    f2 = rng.normal(size=(h, w, 6)).astype(np.float32)
    f1 = np.roll(f2, shift, axis=1)
    noisy = f1 + 0.9 * rng.normal(size=f1.shape).astype(np.float32)  # WTA makes errors on these
    result = sgm.match(noisy, f2, left, right, max_disparity=8)
    chex.assert_shape([result.disparity, result.valid, result.outliers, result.raw], (h, w))
    chex.assert_type([result.disparity, result.valid, result.outliers, result.raw],
                     [np.float32, bool, np.uint8, np.int32])
    interior = np.s_[:, 8:]
    wta = stereo.wta_disparity(noisy, f2, max_disparity=8).disparity
    sgm_err = np.abs(result.disparity[interior] - shift).mean()
    wta_err = np.abs(wta[interior] - shift).mean()
    assert sgm_err < 0.1 and wta_err > 3 * sgm_err, (sgm_err, wta_err)
    # With cross-based aggregation (each view's own volume, the rescaled cost) and the census.
    for change in (dict(cbca_before=1), dict(cbca_after=1, normalize_cost=False), dict(cost="sand+census")):
        other = sgm.match(noisy, f2, left, right, max_disparity=8, params=dataclasses.replace(sgm.DEFAULT_PARAMS, **change))
        assert np.abs(other.disparity[interior] - shift).mean() < 0.2, change


# ------------------------------------------------------------------------------- census


def test_census_features_by_hand_and_against_a_loop():
    """A 3x3 image by hand (radius 1: 8 bits, the border replicated), then a loop transcription
    of the definition on a random image at radius 2."""
    img = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]])
    got = sgm.census_features(img, radius=1)
    chex.assert_shape(got, (3, 3, 8))
    # The centre (4) is above its four upper / left neighbours, below the four others.
    np.testing.assert_array_equal(got[1, 1], [1, 1, 1, 1, -1, -1, -1, -1])
    # Corner (0, 0): neighbours replicated from the border; none is below 0.
    np.testing.assert_array_equal(got[0, 0], -np.ones(8))
    rng = np.random.default_rng(21)
    image = rng.uniform(size=(6, 7, 3))
    g = sgm.standardized_gray(image)
    want = np.empty((6, 7, 24))
    for y in range(6):
        for x in range(7):
            k = 0
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    if dy or dx:
                        q = g[min(max(y + dy, 0), 5), min(max(x + dx, 0), 6)]
                        want[y, x, k] = 1.0 if q < g[y, x] else -1.0
                        k += 1
    np.testing.assert_array_equal(sgm.census_features(image, radius=2), want)
    # Two census vectors' cosine is 1 - 2 Hamming / n: the cost sand_cost gives the group.
    a, b = want[2, 3], want[4, 1]
    assert np.dot(a, b) / 24 == pytest.approx(1 - 2 * np.sum(a != b) / 24)
    with pytest.raises(ValueError, match="radius must be an integer >= 1"):
        sgm.census_features(image, radius=0)


def test_match_with_a_census_cost_is_match_on_the_census_groups():
    rng = np.random.default_rng(22)
    f1, f2 = rng.normal(size=(2, 6, 21, 4)).astype(np.float32)
    left, right = rng.uniform(size=(2, 6, 21))
    quick = dict(subpixel=False, median=0, blur_sigma=0.0)
    c1, c2 = sgm.census_features(left), sgm.census_features(right)
    census = sgm.match(f1, f2, left, right, max_disparity=5, params=sgm.SGMParams(cost="census", **quick))
    np.testing.assert_array_equal(
        census.raw, sgm.match(c1, c2, left, right, max_disparity=5, params=sgm.SGMParams(**quick)).raw)
    fused = sgm.match(f1, f2, left, right, max_disparity=5, group_sizes=(1, 3),
                      params=sgm.SGMParams(cost="sand+census", **quick))
    want = sgm.match(np.concatenate([f1, c1], -1), np.concatenate([f2, c2], -1), left, right, max_disparity=5,
                     group_sizes=(1, 3, 24), params=sgm.SGMParams(**quick))
    np.testing.assert_array_equal(fused.disparity, want.disparity)
    with pytest.raises(ValueError, match=r"match: images \(6, 20\) and \(6, 21\) do not match the features' \(6, 21\)"):
        sgm.match(f1, f2, left[:, :20], right, max_disparity=5, params=sgm.SGMParams(cost="census", **quick))
    with pytest.raises(ValueError, match="cost must be one of sand, sand\\+census, census"):
        sgm.SGMParams(cost="ad")
    with pytest.raises(ValueError, match="census_radius must be an integer >= 1"):
        sgm.SGMParams(census_radius=0)
