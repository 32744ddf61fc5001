"""sand_jax.data.rendered_stereo: disparity against reprojection into the right camera, the
occlusion mask against the right view's own depth, photo-consistency of the renders, and class
labels against the geometry of the primitives they name."""

import numpy as np
import pytest

from sand_jax.data import raycast
from sand_jax.data.raycast import Primitive
from sand_jax.data.rendered_stereo import CLASSES, RenderedStereo, primitive_classes
from sand_jax.data.scenes import Scene, depth_map, pixel_rays, project

HW, D = (32, 64), 16
SEED = 3


@pytest.fixture(scope="module")
def drawn():
    """Three records with their scenes and cameras (rebuilt from the records' own streams)."""
    src = RenderedStereo(image_hw=HW, max_disparity=D, strength=0.0)
    out = []
    for index in range(3):
        scene, left, right, _, depth = src.cameras(np.random.default_rng([SEED, index]))
        out.append((src.get(SEED, index), scene, left, right, depth))
    return out


def _grid():
    h, w = HW
    return np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2).astype(np.float64)


def test_disparity_is_the_reprojection_into_the_right_camera(drawn):
    for record, scene, left, right, depth in drawn:
        grid = _grid()
        z = depth.ravel()
        ok = np.isfinite(z)
        assert ok.mean() > 0.99
        points = left.centre + z[ok, None] * pixel_rays(left, grid[ok])
        uv, z2 = project(right, points)
        d = record.disparity.ravel()[ok]
        np.testing.assert_allclose(uv[:, 0], grid[ok, 0] - d, atol=1e-6)  # x_right = x_left - d
        np.testing.assert_allclose(uv[:, 1], grid[ok, 1], atol=1e-6)  # rectified: same row
        np.testing.assert_allclose(z2, z[ok], rtol=1e-9)
        np.testing.assert_allclose(d, record.focal * record.baseline / z[ok], rtol=1e-6)
        assert record.left.shape == record.right.shape == (*HW, 3)


def test_baseline_fills_the_disparity_range(drawn):
    for record, *_ in drawn:
        d = record.disparity[np.isfinite(record.disparity)]
        assert 0.4 * D < np.percentile(d, 98) and np.percentile(d, 50) < D


def test_nonocc_agrees_with_the_right_views_depth(drawn):
    h, w = HW
    for record, scene, left, right, depth in drawn:
        right_depth = depth_map(scene, right, HW)
        ys, xs = np.nonzero(np.isfinite(depth))
        xr = np.rint(xs - record.disparity[ys, xs]).astype(int)
        inside = (xr >= 0) & (xr < w)
        ys, xs, xr = ys[inside], xs[inside], xr[inside]
        same = np.abs(right_depth[ys, xr] - depth[ys, xs]) < 0.03 * depth[ys, xs]
        vis = record.nonocc[ys, xs]
        assert same[vis].mean() > 0.9  # visible points: the right camera sees that depth there
        if (~vis).sum() > 10:
            assert same[~vis].mean() < 0.5  # occluded ones: something nearer


def test_photo_consistency_along_the_disparity(drawn):
    for record, *_ in drawn:
        ys, xs = np.nonzero(record.nonocc)
        d = record.disparity[ys, xs]

        def error(sign):
            x = xs - sign * d
            ok = (x >= 0) & (x <= HW[1] - 1)
            x0 = np.clip(np.floor(x).astype(int), 0, HW[1] - 2)
            a = (x - x0)[:, None]
            sample = (1 - a) * record.right[ys, x0] + a * record.right[ys, x0 + 1]
            return np.abs(sample - record.left[ys, xs]).mean(axis=1)[ok]

        right_sign, wrong_sign = error(+1), error(-1)
        # Medians: sub-pixel texture detail at 32x64 makes a few pixels differ either way.
        assert np.median(right_sign) < 0.03 and np.median(right_sign) < 0.5 * np.median(wrong_sign)


def test_labels_match_the_geometry(drawn):
    classes = {name: i for i, name in enumerate(CLASSES)}
    grid = _grid()
    for record, scene, left, right, depth in drawn:
        labels = record.labels.ravel()
        assert labels.max() < len(CLASSES)
        points = left.centre + depth.ravel()[:, None] * pixel_rays(left, grid)
        ground = labels == classes["ground"]
        assert ground.any()
        np.testing.assert_allclose(points[ground, 1], 0.0, atol=1e-6)  # the plane y = 0
        assert (np.abs(points[~ground & np.isfinite(points[:, 1]), 1]) > 1e-9).mean() > 0.95
        for kind in ("sphere", "cylinder"):
            sel = labels == classes[kind]
            prims = [p for p in scene.primitives if p.kind == kind]
            if not sel.any():
                continue
            # Each labelled point lies on the surface of one primitive of that kind.
            res = []
            for p in prims:
                local = (points[sel] - p.centre) @ np.asarray(p.rotation).T
                if kind == "sphere":
                    res.append(np.abs(np.linalg.norm(local, axis=1) - p.size[0]))
                else:
                    side = np.abs(np.hypot(local[:, 0], local[:, 2]) - p.size[0])
                    cap = np.abs(np.abs(local[:, 1]) - p.size[1])
                    res.append(np.minimum(side, cap))
            assert np.min(res, axis=0).max() < 1e-6
        sky = labels == classes["sky"]
        if sky.any():
            assert np.linalg.norm(points[sky] - left.centre, axis=1).min() > 20  # the far enclosure
        # The right view's labels agree with the left's at the matching pixels.
        ys, xs = np.nonzero(record.nonocc)
        xr = np.rint(xs - record.disparity[ys, xs]).astype(int)
        assert (record.labels[ys, xs] == record.labels_right[ys, xr]).mean() > 0.9


def test_primitive_classes_hand_built_layout():
    eye = np.eye(3)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 0.99, 0.141], [0.0, -0.141, 0.99]])
    prims = (
        Primitive("rect", np.zeros(3), eye, (100.0, 100.0, 1.0)),         # outdoor ground
        Primitive("box", np.zeros(3), eye, (50.0, 25.0, 50.0)),           # enclosure
        Primitive("box", np.array([5.0, -3, 10]), eye, (2.0, 3.0, 4.0)),  # building (upright)
        Primitive("box", np.array([0.0, -1, 5]), tilt, (1.0, 1.0, 1.0)),  # object box
        Primitive("rect", np.array([0.0, -1, 5]), tilt, (2.0, 0.05, 1.0)),  # strip
        Primitive("rect", np.array([0.0, -1, 5]), tilt, (0.5, 0.3, 1.0)),   # panel
        Primitive("sphere", np.array([1.0, -1, 6]), eye, (0.5, 1.0, 1.0)),
        Primitive("cylinder", np.array([2.0, -1, 6]), eye, (0.2, 1.0, 1.0)),
    )
    scene = Scene(prims, (), ())
    want = ["ground", "sky", "building", "box", "strip", "panel", "sphere", "cylinder"]
    assert [CLASSES[i] for i in primitive_classes(scene)] == want
    indoor = Scene((Primitive("box", np.array([0.0, -1.5, 0]), eye, (4.0, 1.5, 6.0)), prims[2]), (), ())
    assert [CLASSES[i] for i in primitive_classes(indoor)] == ["wall", "box"]  # no street indoors
    assert raycast.cast(prims, np.zeros(3), np.array([[0.0, 1.0, 0.0]])).index[0] in (0, 1)


def test_deterministic_and_bad_settings_raise():
    src = RenderedStereo(image_hw=(16, 32), max_disparity=8, n_objects=(2, 4))
    a, b = src.get(7, 1), src.get(7, 1)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.left, src.get(7, 2).left)
    for kwargs, match in [({"max_disparity": 64}, "max_disparity"), ({"image_hw": (4, 64)}, "image_hw"),
                          ({"photos": ("coffee",)}, "held-out"), ({"disparity_fill": (0.0, 1.0)}, "disparity_fill")]:
        with pytest.raises(ValueError, match=match):
            RenderedStereo(**{"image_hw": (32, 64), **kwargs})
    with pytest.raises(ValueError, match="index"):
        src.get(0, -1)
