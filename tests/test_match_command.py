"""``python -m sand_jax match`` (``sand_jax.match``): two images, keypoints, SAND descriptors,
a matcher, a robust model, the picture and ``matches.npz``.

References: a pair made by ``cv2.warpPerspective`` with a known homography (the recovered
model's corner error, the inlier mask against each match's true reprojection error), OpenCV's
SIFT detector for the keypoints, the matchers' rules written out in NumPy (float64 distance
matrices, mutual nearest neighbours, Lowe's ratio both ways) on descriptors sampled from
:func:`sand_jax.features` by a NumPy bilinear transcription, and hand-computed memory bounds.
Every network call is a 96 x 128 pair of the published 32D-GL weights (one compiled program).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

import sand_jax
from sand_jax import match, models
from sand_jax.__main__ import main
from sand_jax.evaluation.baselines import SIFT

MODEL = "pretrained:32D-GL"
HW = (96, 128)
# A mild perspective warp that keeps most of the image in view.
H_TRUE = np.array([[1.04, 0.05, -4.0], [-0.03, 1.02, 2.0], [2e-4, -1e-4, 1.0]])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """``(a.png, b.png, a, b)``: a photo and its warp by :data:`H_TRUE` (reflected border, so
    that the warp adds no flat region), as float32 RGB in [0, 1]."""
    root = tmp_path_factory.mktemp("match")
    a = cv2.resize(skimage.data.astronaut()[:384, :512], (HW[1], HW[0]), interpolation=cv2.INTER_AREA)
    b = cv2.warpPerspective(a, H_TRUE, (HW[1], HW[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    for name, im in (("a.png", a), ("b.png", b)):
        cv2.imwrite(str(root / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    return root / "a.png", root / "b.png", a.astype(np.float32) / 255, b.astype(np.float32) / 255


@pytest.fixture(scope="module")
def maps(pair):
    """The dense maps of both images, batched as the command batches them (one program)."""
    variables = models.load_model_spec(MODEL).variables
    dense = np.asarray(sand_jax.features(variables, np.stack([pair[2], pair[3]])), np.float64)
    return dense[0], dense[1]


@pytest.fixture(scope="module")
def sift_run(pair, tmp_path_factory):
    """The command with SIFT's keypoints, mnn, a homography and --compare sift: (status, DIR)."""
    out = tmp_path_factory.mktemp("run") / "out"
    code = main(["match", MODEL, str(pair[0]), str(pair[1]), "--out", str(out), "--compare", "sift"])
    return code, out


def _bilinear(dense: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``(H, W, D)`` at ``(x, y)`` points inside the map (pixel centres at integers)."""
    h, w, _ = dense.shape
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    x0, y0 = np.clip(np.floor(x).astype(int), 0, w - 2), np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fy) * ((1 - fx) * dense[y0, x0] + fx * dense[y0, x0 + 1])
            + fy * ((1 - fx) * dense[y0 + 1, x0] + fx * dense[y0 + 1, x0 + 1]))


def _distances(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    return np.sqrt(((d1[:, None, :].astype(np.float64) - d2[None, :, :]) ** 2).sum(-1))


def _mnn(dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fwd, bwd = dist.argmin(1), dist.argmin(0)
    i = np.flatnonzero(bwd[fwd] == np.arange(dist.shape[0]))
    return np.stack([i, fwd[i]], 1), dist[i, fwd[i]]


def _smnn(dist: np.ndarray, th: float) -> tuple[np.ndarray, np.ndarray]:
    """Kornia's match_smnn: mutual nearest neighbours whose ratio test (nearest over second
    nearest, <= th) passes in both directions; the score is the larger ratio."""
    s1, s2 = np.sort(dist, 1), np.sort(dist, 0)
    r1, r2 = s1[:, 0] / s1[:, 1], s2[0] / s2[1]
    pairs, _ = _mnn(dist)
    ratio = np.maximum(r1[pairs[:, 0]], r2[pairs[:, 1]])
    keep = ratio <= th
    return pairs[keep], ratio[keep]


def _sorted_rows(indices: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((indices[:, 1], indices[:, 0]))
    return indices[order], scores[order]


def _sift_locations(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor((image * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)
    found = cv2.SIFT_create(nfeatures=2000).detect(grey, None)
    return np.unique(np.array([k.pt for k in found], np.float32), axis=0)


def _reprojection(points1: np.ndarray, points2: np.ndarray, h: np.ndarray) -> np.ndarray:
    mapped = cv2.perspectiveTransform(points1.reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)
    return np.linalg.norm(mapped - points2, axis=1)


def test_a_known_homography_is_recovered_with_its_inliers(pair, sift_run):
    code, out = sift_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(match.output_names(match.MatchOptions(compare=("sift",))))
    with np.load(out / "matches.npz") as z:
        npz = {k: z[k] for k in z.files}
    assert str(npz["model"]) == "homography" and str(npz["descriptor"]) == "SAND" and str(npz["matcher"]) == "mnn"
    # The keypoints are OpenCV SIFT's locations, each once.
    for key, image in (("keypoints1", pair[2]), ("keypoints2", pair[3])):
        np.testing.assert_array_equal(np.unique(npz[key], axis=0), _sift_locations(image))
    m = npz["points1"].shape[0]
    assert m >= 40 and npz["points2"].shape == (m, 2) and npz["inliers"].shape == (m,) and npz["scores"].shape == (m,)
    np.testing.assert_array_equal(npz["points1"], npz["keypoints1"][npz["indices"][:, 0]])
    np.testing.assert_array_equal(npz["points2"], npz["keypoints2"][npz["indices"][:, 1]])
    # The estimate against the truth: the image corners land within a pixel of the true warp's.
    corners = np.array([[0, 0], [HW[1] - 1, 0], [HW[1] - 1, HW[0] - 1], [0, HW[0] - 1]], np.float64)
    corner_error = np.linalg.norm(
        cv2.perspectiveTransform(corners.reshape(-1, 1, 2), npz["matrix"]).reshape(-1, 2)
        - cv2.perspectiveTransform(corners.reshape(-1, 1, 2), H_TRUE).reshape(-1, 2), axis=1)
    assert corner_error.mean() < 1.0, corner_error
    # The inlier mask against each match's true error: every match the truth puts within a
    # pixel is an inlier, none beyond the threshold (3 px) and a pixel of estimation error.
    true_error = _reprojection(npz["points1"], npz["points2"], H_TRUE)
    assert (true_error < 1).sum() >= 0.8 * m
    assert npz["inliers"][true_error < 1].all()
    assert not npz["inliers"][true_error > 4].any()
    # The picture: the two images side by side (8 px apart) under a title bar.
    picture = cv2.imread(str(out / "matches.jpg"))
    assert picture.shape[0] > HW[0] and picture.shape[1] >= 2 * HW[1] + 8


def test_matches_follow_the_mnn_rule_on_the_sampled_descriptors(sift_run, maps):
    _, out = sift_run
    with np.load(out / "matches.npz") as z:
        k1, k2, indices, scores = z["keypoints1"], z["keypoints2"], z["indices"], z["scores"]
    dist = _distances(_bilinear(maps[0], k1), _bilinear(maps[1], k2))
    ref_idx, ref_scores = _sorted_rows(*_mnn(dist))
    ours_idx, ours_scores = _sorted_rows(indices, scores)
    np.testing.assert_array_equal(ours_idx, ref_idx)
    np.testing.assert_allclose(ours_scores, ref_scores, rtol=1e-4, atol=1e-5)


def test_compare_sift_uses_the_same_keypoints_and_its_own_descriptors(pair, sift_run):
    _, out = sift_run
    with np.load(out / "matches.npz") as z, np.load(out / "matches_sift.npz") as s:
        for key in ("keypoints1", "keypoints2"):
            np.testing.assert_array_equal(s[key], z[key])
        assert str(s["descriptor"]) == "SIFT"
        (v1, ok1), (v2, ok2) = SIFT().describe(pair[2], z["keypoints1"]), SIFT().describe(pair[3], z["keypoints2"])
        rows1, rows2 = np.flatnonzero(ok1), np.flatnonzero(ok2)
        pairs, dist = _mnn(_distances(v1[rows1], v2[rows2]))
        ref_idx, ref_scores = _sorted_rows(np.stack([rows1[pairs[:, 0]], rows2[pairs[:, 1]]], 1), dist)
        ours_idx, ours_scores = _sorted_rows(s["indices"], s["scores"])
        np.testing.assert_array_equal(ours_idx, ref_idx)
        np.testing.assert_allclose(ours_scores, ref_scores, rtol=1e-4, atol=1e-3)
        # SIFT's model is its own, from its own matches.
        assert s["inliers"].shape == (ours_idx.shape[0],) and s["inliers"].sum() >= 10
    compare = cv2.imread(str(out / "compare.jpg"))
    single = cv2.imread(str(out / "matches.jpg"))
    assert compare.shape[0] > 2 * single.shape[0]  # two rows, one per descriptor


def test_smnn_with_a_ratio_and_force_and_the_summary(pair, sift_run, maps, capsys):
    _, out = sift_run
    before = (out / "matches.npz").read_bytes()
    # Without --force the folder is left alone.
    assert main(["match", MODEL, str(pair[0]), str(pair[1]), "--out", str(out), "--matcher", "smnn"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--out {out}" in err and "--force" in err
    assert (out / "matches.npz").read_bytes() == before
    argv = ["match", MODEL, str(pair[0]), str(pair[1]), "--out", str(out), "--matcher", "smnn",
            "--ratio", "0.9", "--model", "none", "--force"]
    assert main(argv) == 0
    line = capsys.readouterr().out.strip().splitlines()[0]
    with np.load(out / "matches.npz") as z:
        k1, k2, indices, scores, inliers = z["keypoints1"], z["keypoints2"], z["indices"], z["scores"], z["inliers"]
        assert str(z["model"]) == "none" and np.isnan(z["matrix"]).all()
    ref_idx, ref_scores = _sorted_rows(*_smnn(_distances(_bilinear(maps[0], k1), _bilinear(maps[1], k2)), 0.9))
    ours_idx, ours_scores = _sorted_rows(indices, scores)
    np.testing.assert_array_equal(ours_idx, ref_idx)
    np.testing.assert_allclose(ours_scores, ref_scores, rtol=1e-4)
    assert not inliers.any()
    assert line.startswith(f"SAND: {k1.shape[0]} / {k2.shape[0]} keypoints, {indices.shape[0]} matches (smnn), no model")


def test_the_resolution_lever_samples_the_reduced_map_at_the_scaled_points():
    # A map of half the image's size: image point x is map point (x + 0.5) / 2 - 0.5.
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(24, 32, 5)).astype(np.float32)
    points = np.array([[0.0, 0.0], [10.0, 7.0], [63.0, 47.0], [21.3, 33.9]], np.float32)
    got = match.describe_at(dense, points, (48, 64))
    # Points beyond the map's last pixel centre (here x 31.25 > 31) take the border's value.
    expected = _bilinear(dense.astype(np.float64), np.clip((points + 0.5) / 2 - 0.5, 0, [31, 23]))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(match.to_map(match.to_map(points, (48, 64), (24, 32)), (24, 32), (48, 64)), points,
                               atol=1e-5)
    assert match.map_hw((480, 640), 0.5) == (240, 320) and match.map_hw((97, 131), 0.25) == (24, 33)
    # SAND's keypoints of a reduced map come back in the image's pixels.
    ys, xs = np.mgrid[0:40, 0:48].astype(np.float64)
    corner = np.stack([np.tanh((xs - 20.3) / 2.0), np.tanh((ys - 17.6) / 2.0)], -1).astype(np.float32)
    image = np.zeros((80, 96, 3), np.float32)
    options = match.MatchOptions(detector="sand", keypoints=5, resolution=0.5)
    found = match.detect(image, corner, options)
    assert found.shape == (1, 2) and np.linalg.norm(found[0] - [(20.3 + 0.5) * 2 - 0.5, (17.6 + 0.5) * 2 - 0.5]) < 0.5
    # dense: every stride-th pixel, row-major.
    grid = match.detect(image, None, match.MatchOptions(detector="dense", stride=32))
    np.testing.assert_array_equal(grid, [[0, 0], [32, 0], [64, 0], [0, 32], [32, 32], [64, 32], [0, 64], [32, 64],
                                         [64, 64]])


def test_too_few_matches_for_the_model_is_one_line_and_writes_nothing(pair, tmp_path, capsys):
    flat = np.full((*HW, 3), 128, np.uint8)  # no SIFT keypoint: refused before the network runs
    for name in ("f1.png", "f2.png"):
        cv2.imwrite(str(tmp_path / name), flat)
    out = tmp_path / "out"
    assert main(["match", MODEL, str(tmp_path / "f1.png"), str(tmp_path / "f2.png"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "too few matches" in err and "0 / 0 keypoints (sift)" in err
    assert "homography needs at least 4" in err
    # Keypoints enough, but a ratio test this strict leaves fewer than 8 matches for F.
    assert main(["match", MODEL, str(pair[0]), str(pair[1]), "--out", str(out), "--model", "fundamental",
                 "--matcher", "smnn", "--ratio", "0.05"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "too few matches for the model: SAND found" in err
    assert "(smnn), a fundamental needs at least 8" in err
    assert not out.exists()


@pytest.mark.parametrize("case, flags, message", [
    ("unreadable", [], "IMAGE1: could not decode image {bad}"),
    ("missing", [], "IMAGE2: missing file: {missing}"),
    ("grey", [], "channels"),
    ("ok", ["--ratio", "0.8"], "--ratio applies to --matcher snn or smnn"),
    ("ok", ["--resolution", "0"], "--resolution must be in (0, 1]"),
    ("ok", ["--compare", "sift,surf"], "--compare takes sift, orb"),
    ("ok", ["--tile", "64,64"], "tile"),
    ("ok", ["--padding", "1000"], "--padding must be 0..512"),
])
def test_bad_input_is_one_line_naming_it(pair, tmp_path, capsys, case, flags, message):
    bad, missing, grey = tmp_path / "bad.png", tmp_path / "none.png", tmp_path / "grey.png"
    bad.write_bytes(b"not a png")
    cv2.imwrite(str(grey), np.full((*HW,), 100, np.uint8))
    first, second = {"unreadable": (bad, pair[1]), "missing": (pair[0], missing), "grey": (pair[0], grey),
                     "ok": (pair[0], pair[1])}[case]
    out = tmp_path / "out"
    assert main(["match", MODEL, str(first), str(second), "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("python -m sand_jax match: error:")
    assert message.format(bad=bad, missing=missing) in err
    if case == "grey":
        assert str(grey) in err and "1 channel (grey)" in err and "3 channels (colour)" in err
    assert not out.exists()


def test_memory_bound_by_hand_and_the_tile_it_suggests():
    # Untiled: 4 H W D bytes of output and 600 B per padded pixel: 480 x 640, D = 32, padding 50.
    need = 4 * 480 * 640 * 32 + 600 * 580 * 740
    assert match.memory_estimate((480, 640), 32) == need
    options = match.MatchOptions()
    match.check_memory([(480, 640), (480, 640)], 32, options, int(need / 0.8) + 1)  # fits
    # Tiled: the stitched encoder maps (80 B per padded pixel) and one tile with the encoder's
    # reach (215 px) on either side. A tile of 256 px or more spans this image's padded size,
    # costing more than no tiling; 128 px: (128 + 430)^2 padded pixels, 248 MiB.
    tiled = 4 * 480 * 640 * 32 + 80 * 580 * 740 + 600 * (128 + 430) ** 2
    assert match.memory_estimate((480, 640), 32, tile=(128, 128)) == tiled
    with pytest.raises(match.MatchError, match=r"IMAGE1 \(640x480 px\) needs about 283 MiB .* pass --tile 128,128 "
                                               r"\(about 248 MiB\)"):
        match.check_memory([(480, 640), (480, 640)], 32, options, int(need / 0.8) - 1)
    with pytest.raises(match.MatchError, match=r"IMAGE2 .*even tiled it does not fit: pass --resolution"):
        match.check_memory([(48, 64), (4800, 6400)], 32, options, 64 * 2**20)


def test_match_picture_against_a_hand_drawn_reference():
    from sand_jax.visualize import match_picture

    a = np.full((10, 12, 3), 0.2, np.float32)
    b = np.full((14, 9, 3), 0.6, np.float32)
    empty = match_picture(a, b, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool), gap=3)
    ref = np.full((14, 12 + 3 + 9, 3), 255, np.uint8)
    ref[:10, :12] = 51
    ref[:, 15:] = 153
    np.testing.assert_array_equal(empty, ref)
    drawn = match_picture(a, b, np.array([[2.0, 5.0]]), np.array([[4.0, 5.0]]), np.array([True]), gap=3)
    # A horizontal green line from (2, 5) to (15 + 4, 5), through the white gap (anti-aliased:
    # green on row 5, blended on rows 4 and 6; the end dots reach rows 3..7), nothing beyond.
    r, g, b_ = drawn[5, 13].astype(int)
    assert g > 180 and r < 80 and b_ < 80, drawn[5, 13]
    np.testing.assert_array_equal(drawn[:2], ref[:2])
    np.testing.assert_array_equal(drawn[9:], ref[9:])
    outlier = match_picture(a, b, np.array([[2.0, 5.0]]), np.array([[4.0, 5.0]]), np.array([False]), gap=3)
    r, g, b_ = outlier[5, 13].astype(int)
    assert r > 180 and g < 80 and b_ < 80, outlier[5, 13]
    with pytest.raises(ValueError, match="must be"):
        match_picture(a, b, np.zeros((2, 2)), np.zeros((3, 2)), np.zeros(2, bool))
