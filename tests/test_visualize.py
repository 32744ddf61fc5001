"""Visualisation: PCA against numpy, colour mapping, plots and PNG round trip."""

import cv2
import numpy as np
import pytest

from sand_jax import visualize


def test_three_channels_map_onto_the_rgb_cube():
    dense = np.zeros((2, 3, 3), np.float32)
    dense[..., 0] = np.arange(6).reshape(2, 3)  # 0..5
    dense[..., 1] = -1.0
    dense[0, 0, 2], dense[1, 2, 2] = 2.0, 4.0
    rgb = visualize.features_to_rgb(dense)
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 3, 3)
    np.testing.assert_array_equal(rgb[..., 0].ravel(), np.rint(np.arange(6) / 5 * 255))
    assert (rgb[..., 1] == 0).all()  # a constant channel maps to 0, not NaN
    assert rgb[0, 0, 2] == 128 and rgb[1, 2, 2] == 255 and rgb[0, 1, 2] == 0


def test_pca_matches_covariance_eigenvectors_and_is_shared_across_images():
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 8))
    coeff = rng.normal(size=(500, 3)) * np.array([5.0, 2.0, 0.5])
    pixels = coeff @ basis + rng.normal(0, 0.01, (500, 8))
    dense = pixels.reshape(20, 25, 8).astype(np.float32)
    pca = visualize.fit_pca([dense])
    cov = np.cov(pixels.T)
    w, v = np.linalg.eigh(cov)
    ref = v[:, ::-1][:, :3].T
    for i in range(3):
        assert abs(np.dot(pca.components[i], ref[i])) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(pca.mean, pixels.mean(axis=0), atol=1e-5)
    # the same descriptor gets the same colour in another image
    other = np.concatenate([dense[:5], rng.normal(size=(5, 25, 8)).astype(np.float32)], axis=0)
    np.testing.assert_array_equal(pca.to_rgb(other)[:5], pca.to_rgb(dense)[:5])
    with pytest.raises(ValueError, match="8 channels"):
        pca.project(np.zeros((2, 2, 5)))


def test_group_panels():
    dense = np.random.default_rng(1).normal(size=(6, 7, 32)).astype(np.float32)
    panels = visualize.group_panels(dense, (11, 11, 10))
    assert len(panels) == 3 and all(p.shape == (6, 7, 3) for p in panels)
    np.testing.assert_array_equal(panels[2], visualize.features_to_rgb(dense[..., 22:]))
    with pytest.raises(ValueError, match="do not split"):
        visualize.group_panels(dense, (11, 11))


def test_plots_and_png_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    hist = visualize.histogram_plot({"positive": rng.normal(0.2, 0.05, 200), "global": rng.normal(1, 0.2, 300)})
    curve = visualize.line_plot({"a": ([1, 2, 3], [10, 50, 90]), "b": ([1, 2, 3], [5, 6, np.nan])}, ylim=(0, 100))
    for im in (hist, curve):
        assert im.dtype == np.uint8 and im.shape == (320, 560, 3)
        assert (im != 255).any()  # something was drawn
    assert not np.array_equal(hist, visualize.histogram_plot({"positive": rng.normal(0.5, 0.05, 200)}))
    disp = visualize.colorize(np.array([[0.0, 1.0], [np.nan, 2.0]]), vmax=2.0)
    assert (disp[1, 0] == 0).all() and disp.shape == (2, 2, 3)
    panel = visualize.mosaic([visualize.labelled(hist, "hist"), curve], columns=1)
    path = tmp_path / "p.png"
    visualize.save_png(path, panel)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, panel)
    with pytest.raises(OSError):
        visualize.save_png(tmp_path / "missing" / "x.png", panel)
