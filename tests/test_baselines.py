"""OpenCV baselines: descriptors at points against direct OpenCV calls and plain numpy."""

import cv2
import numpy as np
import pytest

from sand_jax.evaluation import baselines, metrics
@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    # Smooth random texture (blurred noise) so SIFT/ORB see structure, 60 x 80 RGB uint8.
    noise = rng.uniform(0, 255, (60, 80, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 1.5) * 2 - 128, 0, 255).astype(np.uint8)


def test_orb_matches_opencv_in_the_interior_and_keeps_border_points(image):
    orb = baselines.ORB()
    points = np.array([[40.0, 30.0], [0.0, 0.0], [79.0, 59.0], [40.4, 29.6]], np.float32)
    values, valid = orb.describe(image, points)
    assert values.shape == (4, 32) and values.dtype == np.uint8
    assert valid.all()  # border points survive thanks to the reflect padding
    # Independent reference: plain OpenCV on a larger canvas with the point far from the border.
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    canvas = cv2.copyMakeBorder(gray, 100, 100, 100, 100, cv2.BORDER_REFLECT_101)
    _, ref = cv2.ORB_create().compute(canvas, [cv2.KeyPoint(140.0, 130.0, 31.0, 0.0)])
    np.testing.assert_array_equal(values[0], ref[0])
    # Sub-pixel points are described at the rounded pixel.
    np.testing.assert_array_equal(values[3], values[0])
    assert metrics.hamming(values[0], values[1]) > 0


def test_points_outside_the_image_are_masked_not_misaligned(image):
    for method in (baselines.ORB(), baselines.SIFT()):
        points = np.array([[10.0, 10.0], [-5.0, 3.0], [20.0, 200.0], [50.0, 40.0]], np.float32)
        values, valid = method.describe(image, points)
        np.testing.assert_array_equal(valid, [True, False, False, True])
        assert not values[~valid].any()
        # rows stay aligned with their points
        alone, _ = method.describe(image, points[3:])
        np.testing.assert_array_equal(values[3], alone[0])


def test_sift_matches_opencv_and_is_unit_norm(image):
    sift = baselines.SIFT(size=5.0)
    values, valid = sift.describe(image, np.array([[40.0, 30.0], [2.0, 57.0]], np.float32))
    assert values.shape == (2, 128) and valid.all()
    np.testing.assert_allclose(np.linalg.norm(values, axis=1), 1.0, rtol=1e-5)
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    canvas = cv2.copyMakeBorder(gray, 100, 100, 100, 100, cv2.BORDER_REFLECT_101)
    _, ref = cv2.SIFT_create().compute(canvas, [cv2.KeyPoint(140.0, 130.0, 5.0, 0.0)])
    np.testing.assert_allclose(values[0], ref[0] / np.linalg.norm(ref[0]), atol=1e-6)


def test_patches_against_slicing_and_bilinear(image):
    patches = baselines.Patches(size=5)
    rgb = image.astype(np.float32) / 255.0
    values, valid = patches.describe(image, np.array([[10.0, 20.0], [10.5, 20.0]], np.float32))
    assert values.shape == (2, 75) and valid.all()
    np.testing.assert_allclose(values[0], rgb[18:23, 8:13].reshape(-1), atol=1e-6)
    half = 0.5 * (rgb[18:23, 8:13] + rgb[18:23, 9:14])
    np.testing.assert_allclose(values[1], half.reshape(-1), atol=1e-6)
    dense, dvalid = patches.dense(image)
    assert dense.shape == (60, 80, 75) and dvalid.all()
    grid = baselines.pixel_grid((60, 80))
    at, _ = patches.describe(image, grid)
    np.testing.assert_allclose(dense.reshape(-1, 75), at, atol=1e-6)
    with pytest.raises(ValueError, match="odd"):
        baselines.Patches(size=4)


def test_dense_equals_describe_at_every_pixel(image):
    small = image[:20, :24]
    for method in (baselines.ORB(), baselines.SIFT()):
        dense, valid = method.dense(small)
        assert dense.shape[:2] == (20, 24) and valid.all()
        at, _ = method.describe(small, np.array([[5.0, 7.0], [23.0, 19.0]], np.float32))
        np.testing.assert_array_equal(dense[7, 5], at[0])
        np.testing.assert_array_equal(dense[19, 23], at[1])


def test_shape_errors(image):
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        baselines.SIFT().describe(image, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="multiple of 16"):
        baselines.stereo_bm(image, image, num_disparities=20)
    with pytest.raises(ValueError, match="differ"):
        baselines.stereo_sgbm(image, image[:, :40])


@pytest.mark.parametrize("method", [baselines.stereo_bm, baselines.stereo_sgbm])
def test_opencv_stereo_recovers_a_constant_shift(method):
    rng = np.random.default_rng(3)
    d = 7
    wide = cv2.GaussianBlur(rng.uniform(0, 255, (64, 140)).astype(np.float32), (0, 0), 1.0)
    wide = np.clip((wide - 128) * 3 + 128, 0, 255).astype(np.uint8)
    left = wide[:, d : d + 120]  # left(x) = wide(x + d)
    right = wide[:, 2 * d : 2 * d + 120]  # right(x) = wide(x + 2d) -> left(x) = right(x - d)
    result = method(left, right, num_disparities=16)
    assert result.disparity.shape == (64, 120)
    assert result.valid.mean() > 0.3
    assert np.all(np.isnan(result.disparity[~result.valid]))
    np.testing.assert_allclose(np.median(result.disparity[result.valid]), d, atol=0.25)


def test_bilinear_matches_sand_jax_sample():
    import sand_jax

    rng = np.random.default_rng(5)
    dense = rng.normal(size=(9, 13, 4)).astype(np.float32)
    points = rng.uniform([-2, -2], [15, 11], size=(50, 2)).astype(np.float32)
    points[:3] = [[0, 0], [12, 8], [12.0, 3.5]]
    np.testing.assert_allclose(
        baselines.bilinear(dense, points), np.asarray(sand_jax.sample(dense, points)), atol=1e-5
    )


def test_fill_background_matches_the_kitti_devkit_by_hand():
    nan = np.nan
    d = np.array([
        [nan, 5.0, nan, nan, 2.0, nan],   # left end <- 5, gap <- min(5, 2), right end <- 2
        [nan, nan, nan, nan, nan, nan],   # empty inner row: stays NaN (devkit)
        [1.0, nan, 4.0, 3.0, nan, 9.0],   # gaps <- min(1, 4) and min(3, 9)
        [nan, nan, nan, nan, nan, nan],   # empty last rows <- the last filled row
    ])
    valid = np.isfinite(d)
    want = np.array([
        [5, 5, 2, 2, 2, 2],
        [nan] * 6,
        [1, 1, 4, 3, 3, 9],
        [1, 1, 4, 3, 3, 9],
    ], np.float32)
    np.testing.assert_array_equal(baselines.fill_background(np.nan_to_num(d, nan=-7.0), valid), want)
    top = baselines.fill_background(d[::-1].copy(), valid[::-1].copy())  # empty first row <- first filled
    np.testing.assert_array_equal(top[0], want[2])
    assert np.isnan(baselines.fill_background(d, np.zeros_like(valid))).all()
    with pytest.raises(ValueError, match="bool valid"):
        baselines.fill_background(d, valid.astype(np.uint8))
    with pytest.raises(ValueError, match="not finite at some valid"):
        baselines.fill_background(d, np.ones_like(valid))


def test_rootsift_is_the_square_root_of_l1_normalised_opencv_sift(image):
    from sand_jax.evaluation.baselines import RootSIFT

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    canvas = cv2.copyMakeBorder(gray, 100, 100, 100, 100, cv2.BORDER_REFLECT_101)
    points = np.array([[40.0, 30.0], [12.0, 45.0], [66.0, 8.0], [2.0, 57.0]], np.float32)
    for size in (3.0, 8.0):
        values, valid = RootSIFT(size=size).describe(image, points)
        assert values.shape == (4, 128) and values.dtype == np.float32 and valid.all()
        # Arandjelovic & Zisserman, transcribed: OpenCV's SIFT vector, L1-normalised, square-rooted.
        _, raw = cv2.SIFT_create().compute(
            canvas, [cv2.KeyPoint(float(x) + 100, float(y) + 100, size, 0.0) for x, y in points])
        raw = raw.astype(np.float64)
        reference = np.sqrt(raw / raw.sum(axis=1, keepdims=True))
        np.testing.assert_allclose(values, reference, atol=1e-6)
        # Unit length, and the Euclidean distance is the Hellinger distance of the histograms.
        np.testing.assert_allclose(np.linalg.norm(values, axis=1), 1.0, rtol=1e-5)
        p, q = raw[0] / raw[0].sum(), raw[1] / raw[1].sum()
        assert np.sum((values[0] - values[1]) ** 2) == pytest.approx(2 - 2 * np.sum(np.sqrt(p * q)), abs=1e-5)
    # Points outside the image stay invalid and zero, as SIFT's; dense is describe at every pixel.
    values, valid = RootSIFT().describe(image, np.array([[-5.0, 3.0], [10.0, 10.0]], np.float32))
    np.testing.assert_array_equal(valid, [False, True])
    assert not values[0].any()
    small = image[:20, :24]
    dense, dvalid = RootSIFT().dense(small)
    at, _ = RootSIFT().describe(small, np.array([[5.0, 7.0]], np.float32))
    assert dense.shape == (20, 24, 128) and dvalid.all()
    np.testing.assert_array_equal(dense[7, 5], at[0])
