"""The long synthetic KITTI route (write_synthetic_kitti_route): poses against hand-computed
route geometry, the stereo calibration against f * b / z, the fast ray caster against the
scene's reference caster, determinism, one-line errors, and the default corridor unchanged."""

import hashlib
import math
import os

import cv2
import numpy as np
import pytest

from sand_jax.data import formats, synthetic
from sand_jax.data.photos import load_photo
from sand_jax.data.synthetic import (
    CAMERA_T, check_route, plan_route, route_length, route_poses, write_synthetic_kitti,
    write_synthetic_kitti_route,
)
from sand_jax.odometry import kitti_errors

HW = (16, 48)
R = 40 / math.pi  # a quarter turn of this radius is 20 m long


@pytest.fixture(scope="module")
def route_seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("route")
    gt = write_synthetic_kitti_route(root, n_frames=3, image_hw=HW, speed=1.5, supersample=1)
    return root, gt


def _yaw(pose):
    return math.atan2(pose[0, 2], pose[2, 2])  # camera z = (sin yaw, 0, cos yaw)


def test_route_poses_follow_a_hand_computed_quarter_turn():
    for sign in (1.0, -1.0):
        route = (("straight", 5.0), ("turn", sign * 90.0, R), ("straight", 5.0))
        poses = route_poses(route, 31, 1.0)
        # Straight 5 m, then 20 m of arc about the centre (sign R, 5), then 5 m along sign x.
        expect = {
            0: (0.0, 0.0, 0.0), 5: (0.0, 5.0, 0.0),
            15: (sign * (R - R / math.sqrt(2)), 5 + R / math.sqrt(2), sign * math.pi / 4),
            25: (sign * R, 5 + R, sign * math.pi / 2), 30: (sign * (R + 5), 5 + R, sign * math.pi / 2),
        }
        for i, (x, z, yaw) in expect.items():
            np.testing.assert_allclose(poses[i, :3, 3], [x, 0.0, z], atol=1e-9)
            assert _yaw(poses[i]) == pytest.approx(yaw, abs=1e-9)
        for p in poses:  # rigid: a rotation about y, the camera at its height
            np.testing.assert_allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-12)
            assert np.linalg.det(p[:3, :3]) == pytest.approx(1.0)
            np.testing.assert_allclose(p[1, :], [0, 1, 0, 0], atol=1e-12)
            np.testing.assert_allclose(p[3], [0, 0, 0, 1])
        # On the arc (frames 5..25) every point is R from the centre, and steps are chords.
        centre = np.array([sign * R, 5.0])
        np.testing.assert_allclose(np.linalg.norm(poses[5:26][:, [0, 2], 3] - centre, axis=1), R, atol=1e-9)
        steps = np.linalg.norm(np.diff(poses[:, [0, 2], 3], axis=0), axis=1)
        np.testing.assert_allclose(steps[5:25], 2 * R * math.sin(0.5 / R), atol=1e-9)
        np.testing.assert_allclose(steps[:5], 1.0, atol=1e-12)
        np.testing.assert_allclose(steps[25:], 1.0, atol=1e-12)


def test_planned_route_is_long_turns_both_ways_and_kitti_metric_is_defined():
    route = plan_route(300.0, seed=0)
    assert route_length(route) >= 320.0
    turns = [s[1] for s in route if s[0] == "turn"]
    assert len(turns) >= 2 and min(turns) < 0 < max(turns)
    assert plan_route(300.0, seed=0) == route and plan_route(300.0, seed=1) != route
    poses = route_poses(route, 311, 1.0)
    # The devkit's segments exist from 100 m up to 300 m; a perfect estimate scores 0.
    for lengths in ((100.0,), (300.0,)):
        k = kitti_errors(poses, poses, lengths=lengths)
        assert k is not None and k["segments"] >= 1 and k["t_err_pct"] == pytest.approx(0.0, abs=1e-9)
    # Yaw sums the turns: the heading after the route is the signed sum of the turn angles.
    end = route_poses(route, 2, route_length(route))[-1]
    heading = math.radians(sum(turns))
    assert (math.cos(_yaw(end)), math.sin(_yaw(end))) == pytest.approx((math.cos(heading), math.sin(heading)))


def test_written_sequence_layout_poses_and_stereo_baseline(route_seq):
    root, gt = route_seq
    seq = os.path.join(root, "sequences", "00")
    for cam in range(4):
        assert sorted(os.listdir(os.path.join(seq, f"image_{cam}"))) == [f"{i:06d}.png" for i in range(3)]
    assert formats.read_image(os.path.join(seq, "image_2", "000000.png")).shape == HW + (3,)
    np.testing.assert_allclose(formats.read_kitti_poses(os.path.join(root, "poses", "00.txt")), gt.poses, atol=1e-9)
    np.testing.assert_array_equal(gt.poses, route_poses(gt.route, 3, 1.5))
    assert len(formats.read_velodyne(os.path.join(seq, "velodyne", "000002.bin"))) > 100

    # A surface point seen by camera 2 projects into camera 3, by the calibration file, with
    # disparity f * b / z (b = 0.533 m: the colour cameras' KITTI-like baseline).
    calib = formats.read_kitti_calib(os.path.join(seq, "calib.txt"))
    f, b = 0.58 * HW[1], CAMERA_T[2][0] - CAMERA_T[3][0]
    pose = gt.poses[1]
    centre2 = pose[:3, :3] @ -np.array(CAMERA_T[2]) + pose[:3, 3]
    pix = np.array([[x, y, 1.0] for x in (5.0, 24.0, 40.0) for y in (3.0, 8.0, 14.0)])
    k = calib["P2"][:, :3]
    dirs = pix @ np.linalg.inv(k).T @ pose[:3, :3].T
    t, hit, _ = gt.scene.cast(centre2, dirs)
    assert (hit >= 0).all()
    world = centre2 + t[:, None] * dirs
    cam0 = (world - pose[:3, 3]) @ pose[:3, :3]
    h = np.concatenate([cam0, np.ones((len(cam0), 1))], axis=1)
    u2, u3 = (h @ calib[p].T for p in ("P2", "P3"))
    u2, u3 = u2[:, :2] / u2[:, 2:], u3[:, :2] / u3[:, 2:]
    np.testing.assert_allclose(u2, pix[:, :2], atol=1e-6)  # P2 is the camera that was cast
    z = cam0[:, 2] + CAMERA_T[2][2]
    np.testing.assert_allclose(u2[:, 0] - u3[:, 0], f * b / z, rtol=2e-3)  # the 1 mm z offsets
    np.testing.assert_allclose(u2[:, 1], u3[:, 1], atol=0.02)


def test_stereo_images_are_photo_consistent(tmp_path):
    # Camera 3's image, sampled where camera 2's surface points project, has camera 2's colours
    # (a wrong baseline or camera centre would not).
    hw = (48, 144)
    gt = write_synthetic_kitti_route(tmp_path, n_frames=2, image_hw=hw, speed=1.0, cameras=(2, 3),
                                     lidar=False, supersample=1)
    seq = os.path.join(tmp_path, "sequences", "00")
    im2, im3 = (formats.read_image(os.path.join(seq, f"image_{c}", "000001.png")) for c in (2, 3))
    pose = gt.poses[1]
    k = gt.projections[2][:, :3]
    ys, xs = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
    centre2 = pose[:3, :3] @ -np.array(CAMERA_T[2]) + pose[:3, 3]
    dirs = pix @ np.linalg.inv(k).T @ pose[:3, :3].T
    t, hit, _ = gt.scene.cast(centre2, dirs)
    assert (hit >= 0).mean() > 0.5  # the rest is sky
    t[hit < 0] = 1.0  # (sky pixels get a finite stand-in point, dropped below)
    world = centre2 + t[:, None] * dirs
    cam0 = (world - pose[:3, 3]) @ pose[:3, :3]
    u3 = np.concatenate([cam0, np.ones((len(cam0), 1))], axis=1) @ gt.projections[3].T
    u3 = u3[:, :2] / u3[:, 2:]
    centre3 = pose[:3, :3] @ -np.array(CAMERA_T[3]) + pose[:3, 3]
    reach, _, _ = gt.scene.cast(centre3, world - centre3)
    ok = (hit >= 0) & (reach > 1 - 1e-6) & (u3[:, 0] > 1) & (u3[:, 0] < hw[1] - 2)
    assert ok.sum() > 0.4 * ok.size

    def diff(shift):
        m = np.stack([u3[:, 0] + shift, u3[:, 1]], axis=1)[ok].astype(np.float32)
        s = cv2.remap(im3, m[:, 0].reshape(-1, 1), m[:, 1].reshape(-1, 1), cv2.INTER_LINEAR)
        return float(np.median(np.abs(s.reshape(-1, 3) - im2.reshape(-1, 3)[ok])))

    assert diff(0.0) < 0.02
    assert diff(0.0) < 0.5 * min(diff(-3.0), diff(3.0))


def test_fast_caster_and_range_culling_equal_the_reference_caster(route_seq):
    _, gt = route_seq
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(4000, 3))
    for pose in gt.poses:
        centre = pose[:3, 3] + [0.1, -0.2, 0.3]
        t_ref, i_ref, c_ref = gt.scene.cast(centre, dirs)
        t_all, i_all, c_all = synthetic._PlaneBatch(gt.scene.planes).cast(centre, dirs)
        np.testing.assert_array_equal(i_all, i_ref)
        np.testing.assert_allclose(t_all, t_ref, rtol=1e-9)
        np.testing.assert_allclose(c_all, c_ref, atol=1e-5)
        # Culling keeps every surface that a ray meets within the drawing range.
        t_near, _, c_near = synthetic._near(gt.scene, centre, None).cast(centre, dirs)
        close = t_ref * np.linalg.norm(dirs, axis=1) < synthetic.ROUTE_DRAW_RANGE
        np.testing.assert_allclose(t_near[close], t_ref[close], rtol=1e-9)
        np.testing.assert_allclose(c_near[close], c_ref[close], atol=1e-5)


def test_surfaces_keep_off_the_road(route_seq):
    _, gt = route_seq
    whole = route_poses(gt.route, 200, route_length(gt.route) / 199)[:, [0, 2], 3]

    def distance(p, xz):  # from points (N, 2) to a wall's foot, a segment in the x-z plane
        a, b = p.origin[[0, 2]], (p.origin + p.size[0] * p.u)[[0, 2]]
        s = np.clip(((xz - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(xz - (a + s[:, None] * (b - a)), axis=1).min()

    # Plane 0 is the ground under the road, the last two the walls across the road 5 m
    # behind the start and at the route's end (20 m past the last frame of a planned route).
    for p in gt.scene.planes[1:]:
        assert abs(p.v @ [0, 1, 0]) == pytest.approx(1.0)  # upright
    for p in gt.scene.planes[1:-2]:
        assert distance(p, whole) > 2.5, p.origin
    for p in gt.scene.planes[-2:]:
        assert distance(p, gt.poses[:, [0, 2], 3]) >= 5.0 - 1e-9


def test_deterministic_in_the_seed(tmp_path):
    def files(root, seed):
        write_synthetic_kitti_route(root, n_frames=2, image_hw=(12, 40), seed=seed, supersample=1,
                                    cameras=(2,), lidar=True)
        out = {}
        for d, _, names in os.walk(root):
            for n in names:
                with open(os.path.join(d, n), "rb") as fh:
                    out[os.path.relpath(os.path.join(d, n), root)] = fh.read()
        return out

    a, b, c = files(tmp_path / "a", 0), files(tmp_path / "b", 0), files(tmp_path / "c", 3)
    assert a == b and len(a) == 7  # 2 images, 2 scans, calib, times and the poses
    # (Two frames 1 m apart drive straight whatever the seed: the poses agree, the scene does not.)
    assert a["sequences/00/velodyne/000001.bin"] != c["sequences/00/velodyne/000001.bin"]
    assert a["sequences/00/image_2/000000.png"] != c["sequences/00/image_2/000000.png"]


# The corridor of write_synthetic_kitti at n_frames=2, 12x40, supersample 1, as written before
# the route was added (commit 6f9b660): pixels (decoded) and file bytes.
CORRIDOR_SHA256 = {
    "sequences/00/image_0/000001.png": "3337cd92eefcf9a4c3003535f8d5fa61e7872d70b834de0ee96b5f169b5d8afc",
    "sequences/00/image_2/000000.png": "822b13b744a31458a3ffd92fa184c5e01586a87c6126dcf113be4e21ee7ce6b3",
    "sequences/00/image_3/000001.png": "644e35895e60b6cb401a2f447deb28c21e6fce0946a8994ab8088a93675f0ddc",
    "sequences/00/velodyne/000001.bin": "21f1cb773c644ced2aeda24a0b4a50081c5755b025aac9817b9135b55b66c6c1",
    "poses/00.txt": "633545c6ae296816b079208c0a7e0f238033ee666af0ed3a4df7669d02b32774",
    "sequences/00/calib.txt": "fc99c7cf42f0becb8579d1fc5bb8e59fca103c93609a621b195ebdcf7da4915d",
}


def test_default_corridor_is_unchanged(tmp_path):
    gt = write_synthetic_kitti(tmp_path, n_frames=2, image_hw=(12, 40), supersample=1)
    assert gt.route == ()
    for rel, digest in CORRIDOR_SHA256.items():
        path = os.path.join(tmp_path, rel)
        data = cv2.imread(path, cv2.IMREAD_UNCHANGED).tobytes() if rel.endswith(".png") else open(path, "rb").read()
        assert hashlib.sha256(data).hexdigest() == digest, rel

    # From first principles: the poses (the generator's RNG draws two panel offsets, then the
    # yaw rate) and one ground pixel of camera 2, frame 0 (the ray meets the ground 6 m ahead,
    # before any panel; the ground texture is immunohistochemistry at 256 px wide, 24 px/m,
    # its corner at x = -6, z = -5).
    rng = np.random.default_rng([0, 20190616])
    rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)
    yaw = rng.uniform(0.01, 0.02)
    poses = formats.read_kitti_poses(os.path.join(tmp_path, "poses", "00.txt"))
    for i in range(2):
        c, s = math.cos(yaw * i), math.sin(yaw * i)
        np.testing.assert_allclose(poses[i, :3, :3], [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-12)
        np.testing.assert_allclose(poses[i, :3, 3], [0.15 * math.sin(0.4 * i), 0.02 * math.sin(0.7 * i), 0.8 * i],
                                   atol=1e-12)
    h, w = 12, 40
    f, cx, cy = 0.58 * w, (w - 1) / 2 + 1.3, (h - 1) / 2 - 0.7
    x, y = 20, 11
    d = np.array([(x - cx) / f, (y - cy) / f, 1.0])
    centre = -np.array(CAMERA_T[2])
    t = (1.65 - centre[1]) / d[1]
    hit = centre + t * d
    assert 5 < hit[2] < 7
    photo = load_photo("immunohistochemistry")
    tex = cv2.resize(photo, (256, round(photo.shape[0] * 256 / photo.shape[1])), interpolation=cv2.INTER_AREA)
    tx, ty = (hit[0] + 6) * 24, (hit[2] + 5) * 24
    x0, y0 = int(math.floor(tx)), int(math.floor(ty))
    fx, fy = tx - x0, ty - y0
    th, tw = tex.shape[:2]
    texel = lambda yy, xx: tex[yy % th, xx % tw].astype(np.float64)  # noqa: E731
    rgb = ((1 - fx) * (1 - fy) * texel(y0, x0) + fx * (1 - fy) * texel(y0, x0 + 1)
           + (1 - fx) * fy * texel(y0 + 1, x0) + fx * fy * texel(y0 + 1, x0 + 1))
    png = cv2.imread(os.path.join(tmp_path, "sequences", "00", "image_2", "000000.png"))[y, x, ::-1]
    np.testing.assert_allclose(png, np.round(np.clip(rgb, 0, 1) * 255), atol=1)


@pytest.mark.parametrize("kwargs, message", [
    (dict(n_frames=1), "n_frames must be an integer >= 2"),
    (dict(speed=0.0), "speed must be > 0"),
    (dict(speed=float("nan")), "speed must be > 0"),
    (dict(image_hw=(4, 40)), "image_hw too small"),
    (dict(cameras=(4,)), "cameras must be"),
    (dict(cameras=()), "cameras must be"),
    (dict(supersample=0), "supersample must be"),
    (dict(supersample=100), "supersample must be an integer >= 1 and at most 8"),  # 10^4 rays a pixel
    (dict(image_hw=(100000, 40)), "image_hw too large"),
    (dict(route=(("straight", 2.0),)), "route is 2.0 m long, shorter than 5 frames"),
    (dict(route=(("zigzag", 2.0),)), "route segment 0 must be"),
    (dict(route=(("straight", 20.0), ("turn", 90.0, 5.0))), "route segment 1: a turn needs"),
    (dict(route=(("straight", -1.0),)), "route segment 0: a straight needs"),
    (dict(route=()), "route must be a non-empty list"),
])
def test_bad_options_are_one_line_errors_and_nothing_is_written(tmp_path, kwargs, message):
    args = dict(n_frames=5, image_hw=(12, 40), supersample=1) | kwargs
    with pytest.raises(ValueError, match=message) as e:
        write_synthetic_kitti_route(tmp_path / "out", **args)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()


def test_check_route_normalises():
    assert check_route([["straight", 3], ("turn", -45, 12)]) == (("straight", 3.0), ("turn", -45.0, 12.0))


def test_command_line_writes_the_route_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "kitti"
    assert synthetic.main(["--out", str(out), "--frames", "2", "--size", "12x40", "--supersample", "1",
                           "--cameras", "2,3", "--no-lidar", "--speed", "2"]) == 0
    assert "2 frames, 2.0 m" in capsys.readouterr().out
    seq = out / "sequences" / "00"
    assert sorted(os.listdir(seq)) == ["calib.txt", "image_2", "image_3", "times.txt"]
    assert formats.read_kitti_poses(out / "poses" / "00.txt").shape == (2, 4, 4)
    for argv, message in [
        (["--frames", "1"], "n_frames must be an integer >= 2"),
        (["--size", "12by40"], "--size must be HxW"),
        (["--cameras", "2,x"], "--cameras must be numbers 0-3"),
        (["--speed", "-1"], "speed must be > 0"),
        (["--sequence", "../x"], "--sequence must be a plain name"),
    ]:
        with pytest.raises(SystemExit) as e:
            synthetic.main(["--out", str(tmp_path / "bad"), "--size", "12x40"] + argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and err.count("\n") == 1, err
        assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit) as e:  # an existing sequence is not overwritten
        synthetic.main(["--out", str(out), "--frames", "2", "--size", "12x40"])
    assert e.value.code == 2 and "exists and is not empty" in capsys.readouterr().err


def test_command_line_never_overwrites_and_refuses_blocked_folders(tmp_path, capsys):
    """An existing poses/00.txt was silently replaced (Y1); DIR/sequences/00 as a file was a
    traceback (Y2). Both are one line, exit 2, with nothing written."""
    args = ["--frames", "2", "--size", "12x40", "--supersample", "1", "--cameras", "2", "--no-lidar"]
    out = tmp_path / "kitti"
    (out / "poses").mkdir(parents=True)
    (out / "poses" / "00.txt").write_text("the user's poses\n")
    blocked = tmp_path / "blocked"
    (blocked / "sequences").mkdir(parents=True)
    (blocked / "sequences" / "00").write_text("a file")
    under_file = tmp_path / "file"
    under_file.write_text("x")
    for root, message in [(out, "poses/00.txt exists: choose another --out or --sequence"),
                          (blocked, "sequences/00 exists and is not a folder"),
                          (under_file / "k", "is a file, not a folder")]:
        with pytest.raises(SystemExit) as e:
            synthetic.main(["--out", str(root), *args])
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and err.count("\n") == 1, err
    assert (out / "poses" / "00.txt").read_text() == "the user's poses\n"
    assert not (out / "sequences").exists() and sorted(os.listdir(blocked / "sequences")) == ["00"]
    # Another sequence beside it is fine, and the library refuses the same way.
    assert synthetic.main(["--out", str(out), "--sequence", "01", *args]) == 0
    with pytest.raises(ValueError, match="01 exists and is not empty"):
        write_synthetic_kitti_route(out, sequence="01", n_frames=2, image_hw=(12, 40), supersample=1)
    with pytest.raises(ValueError, match="00.txt exists"):
        write_synthetic_kitti(out, n_frames=2, image_hw=(12, 40), supersample=1)
    assert (out / "poses" / "00.txt").read_text() == "the user's poses\n"
