"""Photo split, homography pairs and the Middlebury evaluation pair."""

import cv2
import numpy as np
import pytest

from sand_jax.data.homography import HomographyPairs
from sand_jax.data.middlebury import middlebury_pairs
from sand_jax.data.photos import HELDOUT_PHOTOS, TRAIN_PHOTOS, load_photo
from sand_jax.data.record import DataError

NO_PHOTOMETRIC = dict(brightness=0.0, contrast=0.0, noise_std=0.0, blur_sigma_max=0.0)


def bilinear(image, pts):
    """Plain bilinear sampling (pixel centres at integers) of ``image (H, W, C)`` at (x, y)."""
    x, y = pts[:, 0], pts[:, 1]
    x0 = np.clip(np.floor(x).astype(int), 0, image.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, image.shape[0] - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return (
        image[y0, x0] * (1 - fx) * (1 - fy) + image[y0, x0 + 1] * fx * (1 - fy)
        + image[y0 + 1, x0] * (1 - fx) * fy + image[y0 + 1, x0 + 1] * fx * fy
    )


def texture(seed=0, hw=(240, 300)):
    """A smooth random colour texture in [0.2, 1] (never black, so borders are detectable)."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(0.2, 1.0, size=(hw[0] // 8, hw[1] // 8, 3)).astype(np.float32)
    return cv2.resize(small, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC).clip(0.2, 1.0)


# --- photos -------------------------------------------------------------------------------


def test_photo_split_is_disjoint_and_excludes_evaluation_data():
    assert set(TRAIN_PHOTOS).isdisjoint(HELDOUT_PHOTOS)
    assert {"chelsea", "coffee"} <= set(HELDOUT_PHOTOS)
    for banned in ("stereo_motorcycle", "cat"):  # cat is chelsea under another name.
        assert banned not in TRAIN_PHOTOS + HELDOUT_PHOTOS
    import skimage.data

    chelsea = load_photo("chelsea")
    for name in TRAIN_PHOTOS:
        photo = load_photo(name)
        assert photo.dtype == np.float32 and photo.ndim == 3 and photo.shape[2] == 3
        assert min(photo.shape[:2]) >= 300
        assert 0.0 <= photo.min() and photo.max() <= 1.0
        assert photo.shape != chelsea.shape or not np.array_equal(photo, chelsea)
    np.testing.assert_allclose(load_photo("coffee")[0, 0] * 255, skimage.data.coffee()[0, 0], atol=1e-3)


def test_unknown_photo_is_named():
    with pytest.raises(DataError, match="stereo_motorcycle"):
        load_photo("stereo_motorcycle")


# --- homography pairs -----------------------------------------------------------------------


def test_true_matches_have_identical_colours_without_photometric_changes():
    source = HomographyPairs(TRAIN_PHOTOS, crop_hw=(64, 80), n_positives=256, **NO_PHOTOMETRIC)
    for index in range(len(TRAIN_PHOTOS)):
        rec = source.get(3, index)
        m = rec.matches[rec.valid]
        assert len(m) >= 64
        a, b = bilinear(rec.image1, m[:, :2]), bilinear(rec.image2, m[:, 2:])
        err = np.abs(a - b).mean()
        # A wrong pairing of the same points (image2 points shuffled) is far worse.
        wrong = np.abs(a - bilinear(rec.image2, m[np.random.default_rng(0).permutation(len(m)), 2:])).mean()
        assert err < 0.012, (TRAIN_PHOTOS[index], err)
        assert wrong > 4 * err, (TRAIN_PHOTOS[index], err, wrong)


def test_matches_follow_one_homography_and_avoid_black_borders():
    # A photo no larger than the crop makes image1 show all of it, so image1 points near its
    # edges land next to image2's black border: the case the border check exists for.
    source = HomographyPairs(
        [texture(hw=(64, 64))], crop_hw=(64, 64), n_positives=1000, source_scale_range=(1, 1),
        scale_range=(1.2, 1.6), max_rotation_deg=40, perspective=0.4, max_translation=0.1,
        **NO_PHOTOMETRIC,
    )
    saw_border = False
    for index in range(6):
        rec = source.get(0, index)
        m = rec.matches[rec.valid].astype(np.float64)
        h, _ = cv2.findHomography(m[:, :2], m[:, 2:], 0)
        proj = cv2.perspectiveTransform(m[None, :, :2], h)[0]
        assert np.abs(proj - m[:, 2:]).max() < 1e-2
        for pts, image in ((m[:, :2], rec.image1), (m[:, 2:], rec.image2)):
            assert np.all((pts >= 0) & (pts <= np.array(image.shape[1::-1]) - 1))
        # The texture is never darker than 0.2: a black bilinear tap would show as a dip.
        assert bilinear(rec.image2, m[:, 2:]).min() > 0.19
        saw_border |= bool((rec.image2.max(axis=2) == 0).any())
    assert saw_border  # The strong warps do show black borders, which the matches avoid.


def test_record_shapes_determinism_and_strength_zero():
    source = HomographyPairs(TRAIN_PHOTOS[:2], crop_hw=(48, 56), n_positives=100)
    a, b, c = source.get(0, 5), source.get(0, 5), source.get(1, 5)
    assert a.image1.shape == a.image2.shape == (48, 56, 3)
    assert a.image1.dtype == np.float32 and a.matches.shape == (100, 4) and a.valid.shape == (100,)
    assert 0 <= a.image2.min() and a.image2.max() <= 1
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.image2, c.image2)
    same = HomographyPairs(TRAIN_PHOTOS[:1], crop_hw=(32, 32), n_positives=50, strength=0.0)
    rec = same.get(0, 0)
    np.testing.assert_allclose(rec.image1, rec.image2, atol=1e-6)
    m = rec.matches[rec.valid]
    np.testing.assert_allclose(m[:, :2], m[:, 2:], atol=1e-4)


def test_homography_bad_inputs():
    with pytest.raises(ValueError, match="non-empty"):
        HomographyPairs([])
    with pytest.raises(DataError, match="nope"):
        HomographyPairs(["nope"])
    with pytest.raises(DataError, match=r"photos\[0\]"):
        HomographyPairs([np.zeros((4, 4, 2))])
    with pytest.raises(ValueError, match="max_rotation_deg"):
        HomographyPairs(TRAIN_PHOTOS[:1], max_rotation_deg=-1)


# --- Middlebury -------------------------------------------------------------------------------


def test_middlebury_pairs_are_consistent_with_the_ground_truth():
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    fwd, bwd = middlebury_pairs(scale=0.5, n_positives=2000, seed=0)
    hw = (250, 370)  # round(500 / 2), round(741 / 2) (Python rounds half to even).
    assert fwd.image1.shape == (*hw, 3) and fwd.valid.all()
    m = fwd.matches.astype(np.float64)
    # Undo the documented scaling by hand: x = (x' + 0.5) * W / W' - 0.5.
    sx, sy = 741 / 370, 500 / 250
    x1, y1 = (m[:, 0] + 0.5) * sx - 0.5, (m[:, 1] + 0.5) * sy - 0.5
    x2, y2 = (m[:, 2] + 0.5) * sx - 0.5, (m[:, 3] + 0.5) * sy - 0.5
    np.testing.assert_allclose(x1, np.round(x1), atol=1e-3)  # GT sampled at pixel centres.
    np.testing.assert_allclose(y1, y2, atol=1e-3)
    d = disp[np.round(y1).astype(int), np.round(x1).astype(int)]
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(x1 - x2, d, atol=2e-3)
    # Photo-consistency in the full-resolution images (an independent check of the sign).
    err = np.abs(bilinear(left / 255.0, np.stack([x1, y1], 1)) - bilinear(right / 255.0, np.stack([x2, y2], 1)))
    assert err.mean() < 0.03
    # Reverse direction: same matches swapped, images swapped.
    np.testing.assert_array_equal(bwd.matches, fwd.matches[:, [2, 3, 0, 1]])
    np.testing.assert_array_equal(bwd.image1, fwd.image2)
    np.testing.assert_array_equal(bwd.image2, fwd.image1)


# --- dense maps -------------------------------------------------------------------------------

from sand_jax.data import formats  # noqa: E402
from sand_jax.data.dense_maps import DisparityPairs, FlowPairs  # noqa: E402


def _rows(rec):
    return {tuple(np.round(r, 4)) for r in rec.matches[rec.valid].astype(np.float64)}


def _write_pair(root, dir1, name1, dir2, name2, hw=(6, 8)):
    rng = np.random.default_rng(0)
    formats.write_image(root / dir1 / name1, rng.uniform(size=(*hw, 3)))
    formats.write_image(root / dir2 / name2, rng.uniform(size=(*hw, 3)))


def test_disparity_pairs_png_and_pfm(tmp_path):
    h, w = 6, 8
    disp = np.full((h, w), 2.5)
    disp[:, 0] = 0  # Invalid in the PNG.
    disp[0, 5] = 7.0  # Lands at -2: outside the right image.
    _write_pair(tmp_path, "image_2", "000000_10.png", "image_3", "000000_10.png")
    formats.write_kitti_disparity(tmp_path / "disp_noc_0" / "000000_10.png", disp)
    pfm = disp.copy()
    pfm[:, 0] = np.inf  # Middlebury marks unknown with inf.
    _write_pair(tmp_path, "left", "a.png", "right", "a.png")
    formats.write_pfm(tmp_path / "disparity" / "a.pfm", pfm)
    expected = {
        (x, y, x - 2.5, y) for y in range(h) for x in range(1, w) if x - 2.5 >= 0 and (x, y) != (5, 0)
    }
    kitti = DisparityPairs(tmp_path, n_positives=100, occlusion_radius=None).get(0, 0)
    assert _rows(kitti) == expected
    own = DisparityPairs(tmp_path, left_dir="left", right_dir="right", disparity_dir="disparity",
                         n_positives=100, occlusion_radius=None).get(0, 0)
    assert _rows(own) == expected
    # Occlusion: x = 7 with d = 4.5 (nearer) lands at 2.5, exactly on the match of the far
    # background pixel x = 5 (d = 2.5), which is hidden in the right image and dropped.
    disp2 = disp.copy()
    disp2[2, 7] = 4.5
    formats.write_kitti_disparity(tmp_path / "disp_noc_0" / "000000_10.png", disp2)
    occ = DisparityPairs(tmp_path, n_positives=100).get(0, 0)
    assert (5, 2, 2.5, 2) not in _rows(occ) and (7, 2, 2.5, 2) in _rows(occ)


def test_flow_pairs_kitti_png_and_flo(tmp_path):
    h, w = 6, 8
    flow = np.zeros((h, w, 2))
    flow[..., 0], flow[..., 1] = 1.25, -0.5
    valid = np.ones((h, w), bool)
    valid[3, 3] = False
    _write_pair(tmp_path, "image_2", "000007_10.png", "image_2", "000007_11.png")
    formats.write_kitti_flow(tmp_path / "flow_noc" / "000007_10.png", flow, valid)
    _write_pair(tmp_path, "image1", "f.png", "image2", "f.png")
    formats.write_flo(tmp_path / "flow" / "f.flo", flow, valid)
    expected = {
        (x, y, x + 1.25, y - 0.5) for y in range(1, h) for x in range(w - 2) if (x, y) != (3, 3)
    }
    src = FlowPairs(tmp_path, n_positives=100)
    assert src.paths(0)[1].endswith("000007_11.png")
    assert _rows(src.get(0, 0)) == expected
    own = FlowPairs(tmp_path, image1_dir="image1", image2_dir="image2", flow_dir="flow",
                    image2_rename=None, n_positives=100)
    assert _rows(own.get(0, 0)) == expected


def test_dense_maps_crop_scale_and_errors(tmp_path):
    hw = (20, 30)
    _write_pair(tmp_path, "image_2", "x_10.png", "image_3", "x_10.png", hw=hw)
    formats.write_kitti_disparity(tmp_path / "disp_noc_0" / "x_10.png", np.full(hw, 3.0))
    rec = DisparityPairs(tmp_path, scale=0.5, crop_hw=(8, 12), n_positives=50).get(1, 0)
    assert rec.image1.shape == (8, 12, 3)
    m = rec.matches[rec.valid]
    np.testing.assert_allclose(m[:, 0] - m[:, 2], 1.5)  # Disparity scales with the image.
    with pytest.raises(DataError, match="does not fit"):
        DisparityPairs(tmp_path, crop_hw=(40, 12)).get(0, 0)
    formats.write_kitti_disparity(tmp_path / "disp_noc_0" / "y_10.png", np.full(hw, 3.0))
    with pytest.raises(DataError, match=r"y_10.png has no image .*image_2/y_10"):
        DisparityPairs(tmp_path)
    formats.write_kitti_disparity(tmp_path / "disp_noc_0" / "y_10.png", np.full((5, 5), 3.0))
    _write_pair(tmp_path, "image_2", "y_10.png", "image_3", "y_10.png", hw=hw)
    with pytest.raises(DataError, match=r"y_10.png: map of size \(5, 5\)"):
        DisparityPairs(tmp_path).get(0, 1)
    with pytest.raises(DataError, match="missing folder.*flow_noc"):
        FlowPairs(tmp_path)


# --- registry ---------------------------------------------------------------------------------

from sand_jax.data.depth_pose import DepthPoseSource  # noqa: E402
from sand_jax.data.sources import build_source, parse_source_spec  # noqa: E402
from sand_jax.data.synthetic import write_synthetic_depth_pose  # noqa: E402


def test_build_source_defaults_to_training_photos():
    source = build_source("photos", crop_hw=(32, 32), n_positives=16)
    assert isinstance(source, HomographyPairs) and source.photo_names == list(TRAIN_PHOTOS)
    assert source.get(0, 0).image1.shape == (32, 32, 3)


@pytest.mark.parametrize("photos", [["chelsea"], ["astronaut", "coffee"], ["cat"], ["stereo_motorcycle"]])
def test_build_source_refuses_held_out_photo_names(photos):
    with pytest.raises(ValueError, match="held-out evaluation data"):
        build_source("photos", photos=photos)


def test_build_source_refuses_evaluation_arrays_and_middlebury():
    import skimage.data

    with pytest.raises(ValueError, match=r"photos\[0\] is held-out"):
        build_source("photos", photos=[load_photo("coffee")])
    with pytest.raises(ValueError, match=r"photos\[1\] is held-out"):
        build_source("photos", photos=[load_photo("rocket"), skimage.data.stereo_motorcycle()[1]])
    for name in ("middlebury", "stereo_motorcycle"):
        with pytest.raises(ValueError, match="evaluation-only"):
            build_source(name)


def test_build_source_errors():
    with pytest.raises(ValueError, match=r"unknown data source 'nope'.*'kitti'"):
        build_source("nope")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['crop'\].*crop_hw"):
        build_source("photos", crop=(3, 3))
    with pytest.raises(ValueError, match="needs root"):
        build_source("kitti")
    with pytest.raises(ValueError, match="crop_hw='big'"):
        build_source("photos", crop_hw="big")
    with pytest.raises(ValueError, match="not key=value"):
        parse_source_spec("kitti:root")


def test_string_options_from_a_command_line(tmp_path):
    write_synthetic_depth_pose(tmp_path, n_frames=3, image_hw=(40, 80), supersample=1)
    name, options = parse_source_spec(
        f"depth:root={tmp_path},depth_scale=500,crop_hw=32x64,frame_gap=1+1,"
        "check_target_depth=false,occlusion_radius=none,n_positives=64"
    )
    source = build_source(name, **options)
    assert isinstance(source, DepthPoseSource) and len(source) == 2
    assert source.crop_hw == (32, 64) and source.check_target_depth is False
    assert source.geometry["occlusion_radius"] is None and source.n_positives == 64
    photos = build_source("photos", photos="astronaut+rocket", scale_range="0.9+1.1", crop_hw="16x16")
    assert photos.photo_names == ["astronaut", "rocket"] and photos.crop_hw == (16, 16)
    np.testing.assert_allclose(photos.scale_range, (0.9, 1.1))
