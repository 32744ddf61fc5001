"""SAND's own keypoints (``sand_jax.keypoints``).

References: a brute-force NumPy transcription of the definitions in the module docstring (loops
over pixels, clamped indices for the replicated border, the Gaussian's weights written out),
and a hand-made map whose only corner is known.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from sand_jax.keypoints import detect_sand, distinctiveness


def _brute_score(dense: np.ndarray, sigma: float) -> np.ndarray:
    dense = dense.astype(np.float64)
    h, w, _ = dense.shape
    clamp_y = lambda y: min(max(y, 0), h - 1)  # noqa: E731
    clamp_x = lambda x: min(max(x, 0), w - 1)  # noqa: E731
    gx = np.zeros_like(dense)
    gy = np.zeros_like(dense)
    for y in range(h):
        for x in range(w):
            gx[y, x] = 0.5 * (dense[y, clamp_x(x + 1)] - dense[y, clamp_x(x - 1)])
            gy[y, x] = 0.5 * (dense[clamp_y(y + 1), x] - dense[clamp_y(y - 1), x])
    r = math.ceil(3 * sigma)
    g = np.exp(-np.arange(-r, r + 1) ** 2 / (2 * sigma**2))
    g /= g.sum()
    score = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            m = np.zeros((2, 2))
            for i in range(-r, r + 1):
                for j in range(-r, r + 1):
                    q = (clamp_y(y + i), clamp_x(x + j))
                    v = np.stack([gx[q], gy[q]])  # (2, D)
                    m += g[i + r] * g[j + r] * (v @ v.T)
            score[y, x] = max(np.linalg.eigvalsh(m)[0], 0.0)
    return score


def _brute_detect(score: np.ndarray, n: int, radius: int, border: int, subpixel: bool) -> np.ndarray:
    h, w = score.shape
    found = []
    for y in range(border, h - border):
        for x in range(border, w - border):
            window = score[max(y - radius, 0): y + radius + 1, max(x - radius, 0): x + radius + 1]
            if score[y, x] > 0 and score[y, x] >= window.max():
                found.append((-score[y, x], y * w + x, x, y))
    found.sort()
    points = []
    for _, _, x, y in found[:n]:
        p = [float(x), float(y)]
        if subpixel:
            for axis, (pos, size) in enumerate(((x, w), (y, h))):
                if 1 <= pos <= size - 2:
                    if axis == 0:
                        a, b, c = score[y, x - 1], score[y, x], score[y, x + 1]
                    else:
                        a, b, c = score[y - 1, x], score[y, x], score[y + 1, x]
                    if a - 2 * b + c < 0:
                        p[axis] += float(np.clip(0.5 * (a - c) / (a - 2 * b + c), -0.5, 0.5))
        points.append(p)
    return np.array(points, np.float64).reshape(-1, 2)


@pytest.fixture(scope="module")
def small_map():
    """A smooth random (20, 24, 3) map: blobs upsampled, so it has corners of several strengths
    (5, 9 and 4 maxima with the parametrised radii and borders below)."""
    rng = np.random.default_rng(3)
    coarse = rng.normal(size=(8, 10, 3)).astype(np.float32)
    return cv2.resize(coarse, (24, 20), interpolation=cv2.INTER_CUBIC)


@pytest.fixture(scope="module")
def brute_score(small_map):
    return _brute_score(small_map, 1.5)


def test_score_is_the_structure_tensors_smaller_eigenvalue(small_map, brute_score):
    ours = distinctiveness(small_map, sigma=1.5)
    assert ours.shape == small_map.shape[:2] and ours.dtype == np.float32
    np.testing.assert_allclose(ours, brute_score, rtol=1e-4, atol=1e-6 * brute_score.max())
    # Another window: the Gaussian's truncation radius changes with sigma (ceil(3 sigma)).
    np.testing.assert_allclose(distinctiveness(small_map[:9, :11], sigma=0.8),
                               _brute_score(small_map[:9, :11], 0.8), rtol=1e-4, atol=1e-6 * brute_score.max())


@pytest.mark.parametrize("n, radius, border, subpixel", [(3, 2, 3, True), (100, 1, 0, False), (100, 3, 2, True)])
def test_detect_equals_the_brute_force_transcription(small_map, brute_score, n, radius, border, subpixel):
    ref = _brute_detect(brute_score, n, radius, border, subpixel)
    ours = detect_sand(small_map, n, nms_radius=radius, border=border, sigma=1.5, subpixel=subpixel)
    assert ours.dtype == np.float32 and ours.shape == ref.shape and ref.shape[0] >= 3
    if n == 3:  # the budget cut the candidates (5 of them), keeping the strongest
        assert _brute_detect(brute_score, 100, radius, border, subpixel).shape[0] > n
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_the_corner_of_two_crossing_edges_is_found_at_subpixel_accuracy():
    # Channel 0 changes across x = 12.3 only, channel 1 across y = 9.6 only: the structure
    # tensor is diagonal, its smaller eigenvalue peaks where both edges cross, and nowhere
    # along one edge alone (there one direction leaves the descriptor unchanged).
    ys, xs = np.mgrid[0:24, 0:30].astype(np.float64)
    dense = np.stack([np.tanh((xs - 12.3) / 2.0), np.tanh((ys - 9.6) / 2.0)], axis=-1).astype(np.float32)
    integer = detect_sand(dense, 1, subpixel=False, border=2)
    refined = detect_sand(dense, 1, border=2)
    assert integer.shape == (1, 2)
    np.testing.assert_array_equal(integer[0], [12, 10])
    assert np.linalg.norm(refined[0] - [12.3, 9.6]) < np.linalg.norm(integer[0] - [12.3, 9.6])
    assert np.linalg.norm(refined[0] - [12.3, 9.6]) < 0.2
    # One corner only: a budget of 50 still finds the one maximum (no point along the edges).
    np.testing.assert_array_equal(detect_sand(dense, 50, border=2), refined)


def test_a_flat_map_has_no_keypoints_and_the_budget_is_kept(small_map):
    assert detect_sand(np.ones((20, 20, 4), np.float32), 10).shape == (0, 2)
    assert detect_sand(small_map, 2, nms_radius=1, border=0).shape == (2, 2)


@pytest.mark.parametrize("kwargs, message", [
    ({"dense": np.zeros((4, 4))}, "(H, W, D)"),
    ({"dense": np.full((8, 8, 2), np.nan, np.float32)}, "non-finite"),
    ({"dense": np.zeros((8, 8, 2), np.int32)}, "float"),
    ({"n": 0}, "n must be"),
    ({"nms_radius": -1}, "nms_radius"),
    ({"border": 1.5}, "border"),
    ({"sigma": 0.0}, "sigma"),
])
def test_bad_arguments_are_named(small_map, kwargs, message):
    args = {"dense": small_map, "n": 5, **kwargs}
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        detect_sand(args.pop("dense"), args.pop("n"), **args)
