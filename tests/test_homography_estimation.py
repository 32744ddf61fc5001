"""Homography estimation through the matchers (eval.matching): the corner error against a
hand-computed case, and the pipeline (ORB keypoints, descriptors, sand_jax.matching, OpenCV
RANSAC) on a synthetic warped pair with a known homography."""

import math

import cv2
import numpy as np
import pytest

from eval import matching as matching_script
from eval.matching import estimate_homographies, orb_keypoints
from sand_jax.evaluation import baselines, metrics
from sand_jax.data.photos import load_photo
from sand_jax.data.record import PairRecord

HW = (160, 224)
# Scale 1.04, rotation 3 degrees, a little perspective, a shift: the pair's true homography
# (mild: the baselines describe upright, at a fixed size, as everywhere in the evaluation).
_A = 1.04 * np.array([[math.cos(0.05), -math.sin(0.05)], [math.sin(0.05), math.cos(0.05)]])
H_TRUE = np.array([[_A[0, 0], _A[0, 1], 6.0], [_A[1, 0], _A[1, 1], -9.0], [1e-4, -5e-5, 1.0]])


def test_corner_error_hand_computed():
    # H moves x by x / (1 + 0.01 x): on a 10 x 20 image the corners (0, 0), (19, 0), (19, 9),
    # (0, 9) go to (0, 0), (19 / 1.19, 0), (19 / 1.19, 9 / 1.19), (0, 9).
    h = np.array([[1.0, 0, 0], [0, 1, 0], [0.01, 0, 1]])
    e1 = 19 - 19 / 1.19
    e2 = math.hypot(19 - 19 / 1.19, 9 - 9 / 1.19)
    assert metrics.homography_corner_error(h, np.eye(3), (10, 20)) == pytest.approx((e1 + e2) / 4, rel=1e-12)
    # A pure shift by (3, 4) moves every corner 5 px; an estimate scaled by a constant is the same map.
    shift = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert metrics.homography_corner_error(7 * shift, np.eye(3), (10, 20)) == pytest.approx(5.0)
    assert metrics.homography_accuracy(np.array([0.5, 2.0, 4.0, math.inf]), (1, 3, 5)).tolist() == [25, 50, 75]


@pytest.fixture(scope="module")
def warped_pair():
    photo = load_photo("astronaut")
    image1 = cv2.resize(photo[40:360, 80:528], (HW[1], HW[0]), interpolation=cv2.INTER_AREA)
    image2 = cv2.warpPerspective(image1, H_TRUE, (HW[1], HW[0]), flags=cv2.INTER_LINEAR)
    # Correspondences that fit H_TRUE exactly (what the held-out records carry).
    rng = np.random.default_rng(0)
    c1 = rng.uniform([0, 0], [HW[1] - 1, HW[0] - 1], size=(200, 2))
    c2h = np.concatenate([c1, np.ones((200, 1))], axis=1) @ H_TRUE.T
    matches = np.concatenate([c1, c2h[:, :2] / c2h[:, 2:]], axis=1).astype(np.float32)
    record = PairRecord(image1.astype(np.float32), image2.astype(np.float32), matches,
                        np.ones(200, bool), 200)
    return record, orb_keypoints([record], 600)


class _RandomDescriptors:
    """A method whose descriptors carry no information (the control: RANSAC must fail)."""

    name, binary = "random", False

    def describe(self, image, points):
        rng = np.random.default_rng(len(points))
        return rng.normal(size=(len(points), 16)).astype(np.float32), np.ones(len(points), bool)


def test_sift_recovers_the_homography_within_a_pixel(warped_pair):
    record, keypoints = warped_pair
    assert min(len(k) for k in keypoints[0]) > 300
    r = estimate_homographies(baselines.SIFT(), [record], keypoints)
    assert r["corner_errors"][0] < 1.0 and r["accuracy"] == [100.0, 100.0, 100.0]
    assert r["mean_inliers"] > 50 and r["mean_matches"] >= r["mean_inliers"]
    # ORB's bits through the Hamming path.
    assert estimate_homographies(baselines.ORB(), [record], keypoints)["corner_errors"][0] < 3.0
    bad = estimate_homographies(_RandomDescriptors(), [record], keypoints)
    assert bad["corner_errors"][0] > 5.0 and bad["accuracy"] == [0.0, 0.0, 0.0]


def test_no_keypoints_is_a_failed_estimate(warped_pair):
    record, _ = warped_pair
    empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32))
    r = estimate_homographies(baselines.SIFT(), [record], [empty])
    assert r["corner_errors"] == [math.inf] and r["mean_matches"] == 0


@pytest.mark.parametrize("kwargs, message", [
    (dict(matcher="nn"), "matcher must be one of"),
    (dict(ratio=0.0), "ratio must be in"),
    (dict(ransac_threshold=-1.0), "ransac_threshold must be > 0"),
    (dict(keypoints=[]), "need keypoints for each"),
])
def test_bad_arguments_are_one_line_errors(warped_pair, kwargs, message):
    record, keypoints = warped_pair
    args = dict(keypoints=keypoints) | kwargs
    with pytest.raises(ValueError, match=message) as e:
        estimate_homographies(baselines.SIFT(), [record], **args)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("argv, message", [
    (["--orb-keypoints", "0"], "--orb-keypoints must be at least 1"),
    (["--ratio", "1.5"], "--ratio must be in (0, 1]"),
    (["--ransac-threshold", "0"], "--ransac-threshold must be > 0"),
])
def test_program_bad_options_exit_2_nothing_written(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    assert matching_script.main(["random:8", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()
