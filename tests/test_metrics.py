"""Metrics against hand-computed cases and plain-Python references."""

import math

import chex
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sand_jax.evaluation import metrics
def test_auc_with_ties_hand_computed():
    d_pos = np.array([1.0, 2.0])
    d_neg = np.array([[2.0, 1.0, 0.0], [2.0, 3.0, 1.0]])
    # row 0: 1 + 1/2 + 0; row 1: 1/2 + 1 + 0  -> 3 / 6
    assert metrics.auc(d_pos, d_neg) == pytest.approx(50.0)
    # masking the two losing negatives leaves 1, 1/2, 1/2, 1 -> 3 / 4
    mask = np.array([[True, True, False], [True, True, False]])
    assert metrics.auc(d_pos, d_neg, mask=mask) == pytest.approx(75.0)
    # a per-positive mask drops the whole row: row 1 alone is 1.5 / 3
    assert metrics.auc(d_pos, d_neg, mask=np.array([False, True])) == pytest.approx(50.0)
    assert math.isnan(metrics.auc(d_pos, d_neg, mask=np.zeros(2, bool)))


def test_auc_perfect_and_worst():
    d_pos = np.zeros(4)
    assert metrics.auc(d_pos, np.ones((4, 3))) == 100.0
    assert metrics.auc(d_pos + 2, np.ones((4, 3))) == 0.0
    assert metrics.auc(d_pos, np.zeros((4, 3))) == 50.0


def _auc_reference(d_pos, d_neg):
    total, count = 0.0, 0
    for i in range(len(d_pos)):
        for j in range(d_neg.shape[1]):
            total += 1.0 if d_neg[i, j] > d_pos[i] else 0.5 if d_neg[i, j] == d_pos[i] else 0.0
            count += 1
    return 100.0 * total / count


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(np.int64, st.tuples(st.integers(1, 6), st.integers(1, 5)), elements=st.integers(0, 4))
)
def test_auc_matches_loop_reference_and_is_antisymmetric(d_neg):
    # small integers make ties frequent
    d_pos = d_neg[:, 0][::-1].astype(np.float64)
    ref = _auc_reference(d_pos, d_neg)
    assert metrics.auc(d_pos, d_neg) == pytest.approx(ref)
    assert metrics.auc(d_pos, d_neg) + metrics.auc(-d_pos, -d_neg) == pytest.approx(100.0)


def test_distance_stats():
    d_pos = np.array([0.1, 0.3, 9.0])
    d_neg = np.array([[1.0, 2.0], [0.2, 0.4], [5.0, 5.0]])
    mask = np.array([[True, True], [True, False], [False, False]])
    s = metrics.distance_stats(d_pos, d_neg, mask=mask)
    assert s.mu_pos == pytest.approx(0.2)  # the third positive has no valid negative
    assert s.mu_neg == pytest.approx((1.0 + 2.0 + 0.2) / 3)
    assert s.auc == pytest.approx(100.0 * 2 / 3)
    assert (s.n_pos, s.n_neg) == (2, 3)


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        metrics.auc(np.zeros(2), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="mask"):
        metrics.auc(np.zeros(2), np.zeros((2, 3)), mask=np.zeros((3,), bool))
    with pytest.raises(ValueError, match=r"\(4, 5\)"):
        metrics.bad_pixel_rates(np.zeros((4, 5)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="uint8"):
        metrics.hamming(np.zeros((2, 4)), np.zeros((2, 4)))


def test_hamming_against_unpackbits():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    ref = (np.unpackbits(a, axis=1) != np.unpackbits(b, axis=1)).sum(axis=1)
    np.testing.assert_array_equal(metrics.hamming(a, b), ref)
    assert metrics.hamming(np.array([0b1011], np.uint8), np.array([0b0001], np.uint8)) == 2
    # broadcasting: one query against several candidates
    chex.assert_shape(metrics.hamming(a[:1], b), (7,))


def test_euclidean():
    assert metrics.euclidean(np.array([0.0, 0.0]), np.array([3.0, 4.0])) == pytest.approx(5.0)
    chex.assert_shape(metrics.euclidean(np.zeros((2, 1, 3)), np.ones((4, 3))), (2, 4))


def test_pck_on_a_known_shift():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 100, (10, 2)).astype(np.float64)  # exact arithmetic
    pred = gt.copy()
    pred[:4] += np.array([3.0, 4.0])  # error 5 exactly
    pred[4:6] += np.array([0.0, 1.5])  # error 1.5
    errors = np.linalg.norm(pred - gt, axis=1)
    np.testing.assert_allclose(
        metrics.pck(errors, (1, 2, 3, 5, 10)), [40.0, 60.0, 60.0, 100.0, 100.0]
    )
    # an error equal to the threshold is correct; inf (no prediction) never is
    np.testing.assert_allclose(metrics.pck(np.array([1.0, np.inf]), (1.0, 1e9)), [50.0, 50.0])


def test_mean_matching_accuracy():
    pairs = [np.array([0.5, 2.0, 4.0, 20.0]), np.array([1.0]), np.array([])]
    # pair means at t=1: 25, 100, 0 ; at t=5: 75, 100, 0
    np.testing.assert_allclose(
        metrics.mean_matching_accuracy(pairs, (1.0, 5.0)), [125.0 / 3, 175.0 / 3]
    )


def test_homography_corner_error():
    eye = np.eye(3)
    shift = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert metrics.homography_corner_error(shift, eye, (10, 20)) == pytest.approx(5.0)
    scale = np.diag([2.0, 2.0, 1.0])
    # corners (0,0), (19,0), (19,9), (0,9) move to twice their coordinates
    expected = (0 + 19 + math.hypot(19, 9) + 9) / 4
    assert metrics.homography_corner_error(scale, eye, (10, 20)) == pytest.approx(expected)
    assert metrics.homography_corner_error(None, eye, (10, 20)) == math.inf
    # a corner sent to infinity (here (0, 0): homogeneous w == 0), or a non-finite estimate
    at_infinity = np.array([[1.0, 0, 0], [0, 1, 0], [1, 0, 0]])
    assert metrics.homography_corner_error(at_infinity, eye, (10, 20)) == math.inf
    assert metrics.homography_corner_error(np.full((3, 3), np.nan), eye, (10, 20)) == math.inf
    np.testing.assert_allclose(
        metrics.homography_accuracy(np.array([0.5, 2.0, 4.0, math.inf])), [25.0, 50.0, 75.0]
    )


def test_bad_pixel_rates_on_a_synthetic_disparity():
    h, w = 10, 20
    gt = np.tile(np.linspace(5, 30, w), (h, 1))
    gt[0, :] = np.inf  # 20 invalid ground-truth pixels
    err = np.zeros((h, w))
    err[1, :] = 0.5  # 20 px: good at every threshold
    err[2, :] = -1.5  # 20 px: bad at 1 only
    err[3, :] = 3.0  # 20 px: bad at 1, 2
    err[4, :] = 10.0  # 20 px: bad at 1, 2, 4
    pred = gt + err
    pred[0, :] = 7.0  # predictions where ground truth is invalid are ignored
    pred_valid = np.ones((h, w), bool)
    pred_valid[5, :10] = False  # 10 px without prediction: bad everywhere
    n = (h - 1) * w  # 180 valid ground-truth pixels
    rates = metrics.bad_pixel_rates(pred, gt, pred_valid=pred_valid)
    np.testing.assert_allclose(rates, 100.0 * np.array([70, 50, 30]) / n)
    epe, density = metrics.end_point_error(pred, gt, pred_valid=pred_valid)
    assert density == pytest.approx(100.0 * 170 / 180)
    assert epe == pytest.approx((20 * 0.5 + 20 * 1.5 + 20 * 3 + 20 * 10) / 170)
    # NaN predictions are invalid too
    pred2 = pred.copy()
    pred2[5, :10] = np.nan
    np.testing.assert_allclose(metrics.bad_pixel_rates(pred2, gt), rates)
