"""Robustness sweeps (sand_jax.evaluation.sweeps, eval.matching --sweep): each step's homography
against a NumPy construction (rotation and zoom about the centre point by point, the viewpoint
tilt by back-projecting to the plane, rotating it in 3D and projecting again), the photometric
change against its formula, the pairs' ground truth against the homography, and the command end
to end, where step 0 (the identity pair) gives PCK and MMA 100 for deterministic descriptors;
the best-size table of --sift-sizes against the rows it summarises."""

import json
import math

import cv2
import numpy as np
import pytest

from eval import matching as matching_script
from sand_jax.evaluation import sweeps

HW = (64, 80)


def _apply(h, p):
    q = np.concatenate([p, np.ones((len(p), 1))], axis=1) @ np.asarray(h).T
    return q[:, :2] / q[:, 2:]


@pytest.fixture(scope="module")
def points():
    return np.random.default_rng(3).uniform([0, 0], [HW[1] - 1, HW[0] - 1], size=(50, 2))


def test_steps():
    assert sweeps.SWEEP_STEPS["rotation"] == (0, 15, 30, 45, 60, 75, 90)
    assert sweeps.SWEEP_STEPS["viewpoint"] == (0, 10, 20, 30, 40, 50, 60)
    scale = np.array(sweeps.SWEEP_STEPS["scale"])
    np.testing.assert_allclose(scale[[0, 3, -1]], [0.5, 1.0, 2.0])
    np.testing.assert_allclose(scale[1:] / scale[:-1], 2 ** (1 / 3))  # log steps
    assert sweeps.SWEEP_STEPS["illumination"] == (0, 0.5, 1, 1.5, 2, 2.5, 3)


def test_rotation_and_scale_about_the_centre(points):
    c = np.array([(HW[1] - 1) / 2, (HW[0] - 1) / 2])
    for deg in (0.0, 15.0, 90.0):
        t = math.radians(deg)
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        np.testing.assert_allclose(_apply(sweeps.sweep_homography("rotation", deg, HW), points),
                                   c + (points - c) @ rot.T, atol=1e-9)
    for s in (0.5, 1.26, 2.0):
        np.testing.assert_allclose(_apply(sweeps.sweep_homography("scale", s, HW), points), c + s * (points - c), atol=1e-9)
    np.testing.assert_array_equal(sweeps.sweep_homography("illumination", 2.0, HW), np.eye(3))


def test_viewpoint_is_the_plane_turned_about_the_vertical_axis(points):
    h, w = HW
    f = (w / 2) / math.tan(math.radians(30))  # a 60-degree camera
    for deg in (0.0, 30.0, 60.0):
        t = math.radians(deg)
        # The pixel u sees the plane Z = f at X = (u - c) (Z / f): turn it about the vertical
        # line through (0, 0, f), then project.
        xyz = np.stack([points[:, 0] - (w - 1) / 2, points[:, 1] - (h - 1) / 2, np.full(len(points), f)], 1)
        rel = xyz - [0, 0, f]
        turned = np.stack([math.cos(t) * rel[:, 0] + math.sin(t) * rel[:, 2], rel[:, 1],
                           -math.sin(t) * rel[:, 0] + math.cos(t) * rel[:, 2]], 1) + [0, 0, f]
        expected = f * turned[:, :2] / turned[:, 2:] + [(w - 1) / 2, (h - 1) / 2]
        np.testing.assert_allclose(_apply(sweeps.sweep_homography("viewpoint", deg, HW), points), expected, atol=1e-6)


def test_photometric_change():
    image = np.random.default_rng(0).uniform(0, 1, (5, 6, 3)).astype(np.float32)
    np.testing.assert_array_equal(sweeps.photometric_change(image, 0.0), image)
    t = 2.0
    np.testing.assert_allclose(sweeps.photometric_change(image, t), (image * 0.5) ** 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match=">= 0"):
        sweeps.photometric_change(image, -1.0)


def _photo():
    rng = np.random.default_rng(5)
    photo = cv2.resize(rng.uniform(0, 1, (30, 40, 3)).astype(np.float32), (120, 96), interpolation=cv2.INTER_CUBIC)
    return np.clip(photo + rng.normal(0, 0.08, photo.shape).astype(np.float32), 0, 1)


def test_pairs_ground_truth_and_the_identity_step():
    photo = _photo()
    for kind in sweeps.SWEEPS:
        steps = sweeps.sweep_pairs(kind, [photo], crop_hw=HW, n_points=300, seed=1)
        assert [s.value for s in steps] == list(sweeps.SWEEP_STEPS[kind])
        first = steps[0].records[0]
        identity = steps[[s.value for s in steps].index(1.0 if kind == "scale" else 0.0)]
        np.testing.assert_array_equal(identity.homography, np.eye(3))
        np.testing.assert_array_equal(identity.records[0].image1, identity.records[0].image2)
        # The first view is the photo's centre window at its own resolution.
        np.testing.assert_allclose(first.image1, photo[16:80, 20:100], atol=1e-5)
        for step in steps:
            r = step.records[0]
            assert r.image1 is first.image1 and r.image2.shape == HW + (3,)
            m = r.matches.astype(np.float64)
            assert len(m) > 50 and r.valid.all()
            np.testing.assert_allclose(_apply(step.homography, m[:, :2]), m[:, 2:], atol=1e-3)
            assert np.all((m[:, 2:] >= 0) & (m[:, 2:] <= [HW[1] - 1, HW[0] - 1]))
    # The second view is the photo seen through H: at 90 degrees about the centre every pixel
    # of it sees one photo pixel exactly, photo[16 + c_y - (x - c_x), 20 + c_x + (y - c_y)].
    image2 = sweeps.sweep_pairs("rotation", [photo], crop_hw=HW, steps=[90.0])[0].records[0].image2
    ys, xs = np.mgrid[0:HW[0], 0:HW[1]]
    cx, cy = (HW[1] - 1) / 2, (HW[0] - 1) / 2
    px, py = np.rint(20 + cx + (ys - cy)).astype(int), np.rint(16 + cy - (xs - cx)).astype(int)
    inside = (px >= 0) & (px < 120) & (py >= 0) & (py < 96)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(image2[inside], photo[py[inside], px[inside]], atol=1e-4)
    assert not image2[~inside].any()  # black where the view sees outside the photo
    with pytest.raises(ValueError, match="kind"):
        sweeps.sweep_pairs("spin", [photo])


@pytest.fixture(scope="module")
def command(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    photo = tmp / "texture.png"
    assert cv2.imwrite(str(photo), (np.round(_photo() * 255)).astype(np.uint8)[..., ::-1])
    out = tmp / "out"
    # The shipped model needs no compiled initialisation (random:N does); one image size.
    rc = matching_script.main([
        "pretrained:32D-GL", "--no-random-init", "--no-middlebury", "--no-homography", "--photos", str(photo),
        "--crop", str(HW[0]), str(HW[1]), "--points", "150", "--max-queries", "60", "--keypoints", "40",
        "--radius", "6", "--sweep", "rotation", "--out", str(out)])
    assert rc == 0
    return out


def test_sweep_command_identity_step_and_files(command):
    result = json.loads((command / "sweeps.json").read_text())
    r = result["sweeps"]["rotation"]
    assert r["steps"] == [0, 15, 30, 45, 60, 75, 90] and len(r["homographies"]) == 7
    np.testing.assert_array_equal(r["homographies"][0], np.eye(3))
    np.testing.assert_allclose(r["homographies"][2], sweeps.sweep_homography("rotation", 30, HW))
    assert set(r["methods"]) == {"pretrained 32D-GL", "ORB", "SIFT", "RootSIFT", "patches"}
    for name in ("pretrained 32D-GL", "SIFT", "RootSIFT", "patches"):
        row = r["methods"][name]
        assert len(row["pck3"]) == len(row["mma3"]) == 7
        # The identity pair: every point's own pixel is its nearest descriptor, every keypoint its own match.
        assert row["pck3"][0] == 100.0 and row["mma3"][0] == 100.0, name
    md = (command / "sweeps.md").read_text()
    assert "rotation sweep (degrees)" in md and "| pretrained 32D-GL |" in md and "MMA@3" in md
    image = cv2.imread(str(command / "sweep_rotation.png"))
    assert image is not None and image.shape[1] > image.shape[0]  # the two panels side by side
    assert not (command / "matching.json").exists()  # no held-out set was selected


def test_opencv_curves_where_matplotlib_is_not_used(tmp_path, monkeypatch):
    monkeypatch.setattr(matching_script, "USE_MATPLOTLIB", False)
    panel = matching_script.Panel("scale", "zoom factor", "%", {"a": ([0.5, 1.0, 2.0], [10.0, 90.0, 20.0])}, log2_x=True)
    matching_script.save_curves(str(tmp_path / "c.png"), [panel, panel])
    image = cv2.imread(str(tmp_path / "c.png"))
    assert image is not None and image.shape[1] > image.shape[0]


def test_best_size_rows_mark_the_best_size():
    results = {"SIFT@3": 40.0, "SIFT@8": 55.5, "RootSIFT@3": 61.25, "RootSIFT@8": 61.0}
    rows = matching_script.best_size_rows(results, [3.0, 8.0], lambda v: v)
    assert rows == [["SIFT", "40.0", "55.5*", "8"], ["RootSIFT", "61.2*", "61.0", "3"]]
    assert matching_script.parse_sift_sizes("3, 5,8,5") == [3.0, 5.0, 8.0]
    names = [m.name for m in matching_script.sift_baselines([3.0, 8.0], rootsift=True)]
    assert names == ["SIFT@3", "SIFT@8", "RootSIFT@3", "RootSIFT@8"]
    assert [m.name for m in matching_script.sift_baselines([5.0], rootsift=True)] == ["SIFT", "RootSIFT"]


def test_last_images_computes_each_remembered_view_once():
    calls = []
    remember = matching_script.LastImages(lambda im: calls.append(im) or float(im.sum()), 2)
    a, b, c = np.ones(2), np.ones(3), np.ones(4)
    assert [remember(x) for x in (a, b, a, c, a, b)] == [2.0, 3.0, 2.0, 4.0, 2.0, 3.0]
    # a stays (used most recently when c came), b was dropped for c and computed again.
    assert [len(x) for x in calls] == [2, 3, 4, 3]
    assert remember(np.ones(2)) == 2.0 and len(calls) == 5  # another array of equal values: computed
