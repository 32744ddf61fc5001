"""Issue 36, O7: eval.odometry's APE where evo's Umeyama alignment is degenerate.

On a near-straight drive the shipped model's (straighter) estimate got APE "NA" while ORB's
noisier estimate of the same drive got a number: the better the estimate, the less reported.
The minimum over rigid alignments is defined there too (only the rotation about the path's
axis is free, and it does not change the error); :func:`eval.odometry.se3_ape_rmse` computes
it in closed form. It is checked against evo where evo aligns, against hand computations on
straight and static paths, and against a numerical minimisation over rotations.
"""

import math

import cv2
import numpy as np
import pytest
from scipy.optimize import minimize

pytest.importorskip("evo")
from eval import odometry as program  # noqa: E402


def poses(positions, yaws=None):
    """``(N, 4, 4)`` poses at ``positions`` (N, 3), rotated by ``yaws`` about y (default 0)."""
    out = np.tile(np.eye(4), (len(positions), 1, 1))
    out[:, :3, 3] = positions
    for i, yaw in enumerate(yaws if yaws is not None else np.zeros(len(positions))):
        out[i, :3, :3] = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    return out


def numeric_minimum(gt, est):
    """min over rotations R (rotation vectors from many starts, Nelder-Mead) of the RMSE of
    R x + t against y, with t the optimal translation for R (the means' difference)."""
    y, x = gt[:, :3, 3], est[:, :3, 3]

    def rmse(rvec):
        r = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
        moved = x @ r.T
        moved += y.mean(0) - moved.mean(0)
        return math.sqrt(np.mean(np.sum((moved - y) ** 2, 1)))

    starts = np.random.default_rng(0).uniform(-math.pi, math.pi, (8, 3))
    return min(minimize(rmse, s, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12,
                                                                 "maxiter": 4000}).fun for s in starts)


def evo_ape(gt, est):
    values, reasons = program.evo_errors(gt, est)
    return values["ape_rmse_m"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_closed_form_equals_evo_where_evo_aligns(seed):
    rng = np.random.default_rng(seed)
    gt = poses(np.cumsum(rng.normal(size=(12, 3)), 0), rng.uniform(-0.3, 0.3, 12))
    est = poses(gt[:, :3, 3] @ cv2.Rodrigues(rng.normal(size=3))[0].T + rng.normal(scale=0.2, size=(12, 3)) + 5.0)
    assert program.se3_ape_rmse(gt, est) == pytest.approx(evo_ape(gt, est), rel=1e-9, abs=1e-12)
    mirrored = est.copy()  # a reflection: the best rotation needs Umeyama's sign correction (s = -1)
    mirrored[:, 0, 3] *= -1
    assert program.se3_ape_rmse(gt, mirrored) == pytest.approx(evo_ape(gt, mirrored), rel=1e-9)


def test_straight_and_static_paths_have_their_hand_computed_error():
    """Straight: the truth moves 1 m a frame along z, the estimate 1.1 m a frame along x; the
    best rotation turns x onto z and leaves 0.1 (i - 2.5) m at frame i. Static truth: the best
    the estimate can do is its own spread about its mean. Static both: 0. evo refuses all."""
    i = np.arange(6.0)
    along = lambda axis, step: np.outer(i * step, np.eye(3)[axis])  # noqa: E731
    straight_gt, straight_est = poses(along(2, 1.0)), poses(along(0, 1.1) + [3.0, 1.0, -2.0])
    static = poses(np.zeros((6, 3)))
    cases = [
        (straight_gt, straight_est, 0.1 * math.sqrt(np.mean((i - 2.5) ** 2))),
        (static, straight_est, 1.1 * math.sqrt(np.mean((i - 2.5) ** 2))),
        (static, static, 0.0),
        (straight_gt[:2], straight_est[:2], 0.05),  # two frames: 0.1 m too far apart, half each
    ]
    for gt, est, want in cases:
        assert evo_ape(gt, est) is None  # evo: degenerate covariance
        assert program.se3_ape_rmse(gt, est) == pytest.approx(want, abs=1e-9)


def test_a_straight_truth_against_a_wandering_estimate_matches_a_numerical_minimum():
    """Rank 1 cross-covariance with an estimate off the line: the rotation about the truth's
    axis is free, the minimum is not; against Nelder-Mead over rotations from 8 starts."""
    rng = np.random.default_rng(5)
    gt = poses(np.outer(np.arange(10.0), [0.0, 0.0, 1.0]))
    est = poses(np.outer(np.arange(10.0), [0.6, 0.0, 0.8]) + rng.normal(scale=0.3, size=(10, 3)))
    y, x = gt[:, :3, 3] - gt[:, :3, 3].mean(0), est[:, :3, 3] - est[:, :3, 3].mean(0)
    d = np.linalg.svd(y.T @ x, compute_uv=False)
    assert d[1] < 1e-12 * d[0]  # rank 1 (evo's test of it is absolute: d > 2.2e-16, here by rounding)
    assert program.se3_ape_rmse(gt, est) == pytest.approx(numeric_minimum(gt, est), rel=1e-6)


def test_the_straighter_estimate_is_reported_and_scores_better():
    """O7 as found: a near-straight drive (the truth wanders 2 cm sideways); the model's
    estimate is straight (evo: NA), ORB's wanders 30 cm (evo: a number). Both now have an APE,
    the straighter one the smaller; the table marks the closed-form one and says so."""
    rng = np.random.default_rng(3)
    z = np.arange(20.0) * 0.8
    gt = poses(np.stack([0.02 * np.sin(z), 0.01 * np.cos(z / 3), z], 1))
    model = poses(np.stack([np.zeros_like(z), np.zeros_like(z), 1.01 * z], 1))
    orb = poses(gt[:, :3, 3] + rng.normal(scale=0.3, size=(20, 3)))
    lengths = (1.0,)
    (m, m_reasons), (o, o_reasons) = program._metrics(gt, model, lengths), program._metrics(gt, orb, lengths)
    assert m["ape_rmse_m"] is None and "no SE(3) alignment" in m_reasons["ape_rmse_m"]  # evo's own
    assert o["ape_rmse_m"] == pytest.approx(o["ape_se3_rmse_m"], rel=1e-9)
    assert 0 < m["ape_se3_rmse_m"] < o["ape_se3_rmse_m"]
    f = lambda v, digits=3: "NA" if v is None else f"{v:.{digits}f}"  # noqa: E731
    assert program._ape_cell(m, f) == f"{m['ape_se3_rmse_m']:.3f}{program.CLOSED_FORM_MARK}"
    assert program._ape_cell(o, f) == f"{o['ape_rmse_m']:.3f}"
    # What truly cannot be computed stays NA: an estimate that is not finite.
    bad = model.copy()
    bad[4, 0, 3] = np.nan
    values, reasons = program._metrics(gt, bad, lengths)
    assert values["ape_se3_rmse_m"] is None and "not finite from frame 4" in reasons["ape_se3_rmse_m"]
    assert program._ape_cell(values, f) == "NA"
