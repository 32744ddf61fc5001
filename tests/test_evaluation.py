"""Evaluation library: shared points, table-1 rows, nearest neighbours, matching metrics.

Every function here is NumPy/OpenCV code over records (none is jittable), so the tests call them
directly; chex states the shape and tree checks.
"""

import chex
import cv2
import jax
import numpy as np
import pytest

from sand_jax import evaluation
from sand_jax.evaluation import (
    baselines,
    dense_matching,
    distances,
    eval_points,
    keypoint_matching,
    metrics,
    neighbours,
)
from sand_jax.data.record import PairRecord


def _texture(rng, h, w):
    noise = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 1.0) * 2.5 - 0.75, 0, 1)


def _shift_record(rng, h=50, w=74, shift=(3, 2), n=60, margin=6):
    """image2(x, y) = image1(x - sx, y - sy): the match of c1 is c1 + shift."""
    sx, sy = shift
    big = _texture(rng, h + sy, w + sx)
    image1 = big[sy:, sx:]
    image2 = big[: h, : w]
    # image2(x, y) = big(x, y) = image1(x - sx, y - sy)
    c1 = rng.integers([margin, margin], [w - sx - margin, h - sy - margin], size=(n, 2)).astype(np.float32)
    c2 = c1 + np.array([sx, sy], np.float32)
    matches = np.concatenate([c1, c2], axis=1)
    valid = np.ones(n, bool)
    valid[-5:] = False  # padding rows must be ignored
    matches[-5:] = 0
    return PairRecord(image1, image2, matches, valid, n - 5)


class Constant:
    name, binary = "constant", False

    def describe(self, image, points):
        return np.zeros((len(points), 4), np.float32), np.ones(len(points), bool)


def test_draw_points_is_deterministic_and_respects_the_annuli():
    rng = np.random.default_rng(0)
    records = [_shift_record(rng), _shift_record(rng)]
    a = evaluation.draw_points(jax.random.key(3), records, n_negatives=10)
    b = evaluation.draw_points(jax.random.key(3), records, n_negatives=10)
    c = evaluation.draw_points(jax.random.key(4), records, n_negatives=10)
    for pa, pb, pc, r in zip(a, b, c, records):
        chex.assert_shape([pa.c1, pa.c2], (55, 2))
        chex.assert_shape(list(pa.negatives.values()), (55, 10, 2))
        chex.assert_trees_all_equal(pa, pb)
        assert not np.array_equal(pa.negatives["global"], pc.negatives["global"])
        r_loc = np.linalg.norm(pa.negatives["local"] - pa.c2[:, None], axis=-1)
        assert r_loc.min() >= 1.0 and r_loc.max() < 25.0
        np.testing.assert_array_equal(pa.c2, r.matches[:55, 2:])


def test_distance_table_on_a_perfect_and_a_constant_descriptor():
    rng = np.random.default_rng(1)
    records = [_shift_record(rng, shift=(0, 0))]  # identity: c2 == c1
    key = jax.random.key(0)

    class Perfect:
        name, binary = "perfect", False

        def describe(self, image, points):
            return np.asarray(points, np.float32), np.ones(len(points), bool)

    table = evaluation.distance_table([Perfect(), Constant()], records, key=key)
    points = evaluation.draw_points(key, records)[0]
    perfect = table["perfect"]
    assert perfect["mu_pos"] == pytest.approx(0.0)
    assert perfect["global_auc"] == 100.0 and perfect["local_auc"] == 100.0
    expected = np.linalg.norm(points.negatives["local"] - points.c1[:, None], axis=-1).mean()
    assert perfect["local_mu_neg"] == pytest.approx(expected, rel=1e-6)
    assert perfect["n_pos"] == 55 and perfect["global_n_neg"] == 550
    # all distances tie: every negative scores 1/2
    assert table["constant"]["global_auc"] == 50.0
    assert table["constant"]["local_mu_neg"] == 0.0


def test_binary_rows_report_auc_only_and_masks_are_honoured():
    rng = np.random.default_rng(2)
    records = [_shift_record(rng)]
    row = evaluation.distance_table([baselines.ORB()], records, key=jax.random.key(0))["ORB"]
    assert row["mu_pos"] is None and row["global_mu_neg"] is None
    assert 0.0 <= row["global_auc"] <= 100.0

    class Holes:
        """Describes points with x < 20 only; the rest are invalid."""

        name, binary = "holes", False

        def describe(self, image, points):
            pts = np.asarray(points, np.float32)
            return pts, pts[:, 0] < 20

    key = jax.random.key(1)
    d = evaluation.collect_distances(Holes(), records, evaluation.draw_points(key, records))
    pts = evaluation.draw_points(key, records)[0]
    expect = (pts.c1[:, 0] < 20) & (pts.c2[:, 0] < 20)
    np.testing.assert_array_equal(d.positive_valid, expect)
    np.testing.assert_array_equal(
        d.negative_valid["local"], expect[:, None] & (pts.negatives["local"][..., 0] < 20)
    )


def test_evaluate_distances_with_a_dense_function():
    rng = np.random.default_rng(3)
    records = [_shift_record(rng, shift=(0, 0))]

    def coords(image):
        h, w = image.shape[:2]
        ys, xs = np.mgrid[0:h, 0:w]
        return np.stack([xs, ys], axis=-1).astype(np.float32) * 0.1

    row = evaluation.evaluate_distances(coords, records, key=jax.random.key(0))
    assert set(row) >= {"mu_pos", "global_mu_neg", "global_auc", "local_mu_neg", "local_auc"}
    assert row["mu_pos"] == pytest.approx(0.0, abs=1e-6)
    assert row["global_auc"] == 100.0 and row["local_auc"] == 100.0
    assert row["global_mu_neg"] > row["local_mu_neg"] > 0.1


def test_nearest_neighbours_against_brute_force():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(23, 6)).astype(np.float32)
    c = rng.normal(size=(41, 6)).astype(np.float32)
    ok = rng.uniform(size=41) > 0.3
    d = np.linalg.norm(q[:, None] - c[None], axis=-1)
    d[:, ~ok] = np.inf
    idx, dist = evaluation.nearest_neighbours(q, c, candidate_valid=ok, max_elements=50)
    chex.assert_shape([idx, dist], (23,))
    np.testing.assert_array_equal(idx, d.argmin(axis=1))
    np.testing.assert_allclose(dist, d.min(axis=1), rtol=1e-5)
    qb = rng.integers(0, 256, (9, 32), dtype=np.uint8)
    cb = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    ham = metrics.hamming(qb[:, None], cb[None])
    idx, dist = evaluation.nearest_neighbours(qb, cb, binary=True, max_elements=1)
    np.testing.assert_array_equal(dist, ham.min(axis=1))
    np.testing.assert_array_equal(ham[np.arange(9), idx], ham.min(axis=1))


def test_nearest_neighbours_masks_non_finite_rows():
    """A NaN or inf candidate is never chosen and a NaN query finds nothing (-1, inf); every
    other row gets the brute-force answer of the finite rows alone."""
    rng = np.random.default_rng(6)
    q = rng.normal(size=(7, 4)).astype(np.float32)
    c = rng.normal(size=(9, 4)).astype(np.float32)
    q[2, 1], c[3, 0], c[5, 2] = np.nan, np.inf, np.nan
    idx, dist = evaluation.nearest_neighbours(q, c, max_elements=8)
    d = np.linalg.norm(q[:, None] - c[None], axis=-1)
    d[:, [3, 5]] = np.inf
    rows = [0, 1, 3, 4, 5, 6]
    np.testing.assert_array_equal(idx[rows], d[rows].argmin(axis=1))
    np.testing.assert_allclose(dist[rows], d[rows].min(axis=1), rtol=1e-5)
    assert idx[2] == -1 and dist[2] == np.inf


def test_nearest_in_window_against_brute_force():
    rng = np.random.default_rng(5)
    h, w, dim = 15, 20, 3
    dense = rng.normal(size=(h, w, dim)).astype(np.float32)
    q = rng.normal(size=(12, dim)).astype(np.float32)
    centres = rng.uniform([-1, -1], [w, h], size=(12, 2))
    pts, dist = evaluation.nearest_in_window(q, dense, centres, 4.0, max_elements=10)
    chex.assert_shape(pts, (12, 2))
    chex.assert_shape(dist, (12,))
    ys, xs = np.mgrid[0:h, 0:w]
    for i in range(12):
        cx, cy = np.rint(centres[i])
        inside = (xs - cx) ** 2 + (ys - cy) ** 2 <= 16
        dd = np.where(inside, np.linalg.norm(dense - q[i], axis=-1), np.inf)
        y, x = np.unravel_index(np.argmin(dd), dd.shape)
        np.testing.assert_array_equal(pts[i], [x, y])
        assert dist[i] == pytest.approx(dd.min(), rel=1e-5)


def test_dense_matching_pck_on_a_known_shift():
    rng = np.random.default_rng(6)
    records = [_shift_record(rng, shift=(3, 2))]
    out = evaluation.score_dense_matching(baselines.Patches(size=7), records, radius=10)
    # identical patches on a random texture: every interior point is found exactly
    assert out["global_pck"] == [100.0] * 5 and out["local_pck"] == [100.0] * 5
    assert out["n"] == 55

    class Shifted:
        """Coordinates that put every match exactly 2 px to the right of the truth."""

        name, binary = "shifted", False

        def describe(self, image, points):
            return np.asarray(points, np.float32), np.ones(len(points), bool)

        def dense(self, image):
            h, w = image.shape[:2]
            ys, xs = np.mgrid[0:h, 0:w]
            # image-2 pixel (x, y) looks like image-1 point (x - sx - 2, y - sy)
            return np.stack([xs - 5.0, ys - 2.0], -1).astype(np.float32), np.ones((h, w), bool)

    out = evaluation.score_dense_matching(Shifted(), records, radius=10, max_queries=20)
    np.testing.assert_allclose(out["global_pck"], [0.0, 100.0, 100.0, 100.0, 100.0])
    assert out["n"] == 20


def test_keypoint_matching_on_a_translation():
    rng = np.random.default_rng(7)
    record = _shift_record(rng, h=60, w=80, shift=(4, 3), n=100)
    out = evaluation.score_keypoint_matching(baselines.Patches(size=9), [record], max_keypoints=200)
    assert out["mean_matches"] > 20
    assert out["mma"][0] > 90.0
    assert out["homography_accuracy"] == [100.0, 100.0, 100.0]
    # a record that is not homography-related is refused
    bad = record._replace(matches=record.matches + rng.normal(0, 2, record.matches.shape).astype(np.float32))
    with pytest.raises(ValueError, match="not a homography"):
        evaluation.score_keypoint_matching(baselines.Patches(), [bad])


def test_evaluation_re_exports_every_public_name_from_its_module():
    homes = {
        eval_points: ["DEFAULT_STRATEGIES", "DenseModel", "EvalPoints", "Method", "draw_points"],
        distances: ["Distances", "collect_distances", "distance_table", "evaluate_distances",
                    "summarize_distances"],
        neighbours: ["DEFAULT_MAX_ELEMENTS", "nearest_in_window", "nearest_neighbours"],
        dense_matching: ["score_dense_matching"],
        keypoint_matching: ["detect_keypoints", "fit_homography", "score_keypoint_matching",
                            "mutual_nearest_neighbours"],
    }
    for module, names in homes.items():
        for name in names:
            assert getattr(evaluation, name) is getattr(module, name), name
    exported = sorted(n for names in homes.values() for n in names if n != "DEFAULT_MAX_ELEMENTS")
    assert sorted(evaluation.__all__) == exported


def test_fit_homography_recovers_a_perspective_map_and_refuses_too_few_matches():
    h = np.array([[1.1, 0.05, 3.0], [-0.02, 0.95, -2.0], [1e-4, -2e-4, 1.0]])
    rng = np.random.default_rng(8)
    c1 = rng.uniform(0, 60, (30, 2))
    q = np.concatenate([c1, np.ones((30, 1))], axis=1) @ h.T  # the projection, written out
    matches = np.concatenate([c1, q[:, :2] / q[:, 2:]], axis=1).astype(np.float32)
    image = np.zeros((64, 64, 3), np.float32)
    record = PairRecord(image, image, matches, np.ones(30, bool), 30)
    fitted = evaluation.fit_homography(record)
    chex.assert_shape(fitted, (3, 3))
    np.testing.assert_allclose(fitted / fitted[2, 2], h, rtol=1e-3, atol=1e-5)
    with pytest.raises(ValueError, match="3 valid matches, need at least 4"):
        evaluation.fit_homography(record._replace(valid=np.arange(30) < 3))


def test_nearest_in_window_names_a_wrong_mask_shape():
    with pytest.raises(ValueError, match=r"dense_valid must be \(3, 4\), got \(5,\)"):
        evaluation.nearest_in_window(
            np.zeros((1, 2)), np.zeros((3, 4, 2)), np.zeros((1, 2)), 1.0,
            dense_valid=np.ones(5, bool),
        )
