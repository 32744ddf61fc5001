"""sand_jax.odometry and eval.odometry on a synthetic KITTI sequence with exact poses, the
geometry against OpenCV and hand-built cases, the metrics against hand-computed values."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

import sand_jax.odometry as odometry
from sand_jax.evaluation import baselines
from sand_jax.data import formats
from sand_jax.data.synthetic import CAMERA_T, write_synthetic_kitti

N_FRAMES = 5


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    gt = write_synthetic_kitti(root, n_frames=N_FRAMES, image_hw=(96, 320), supersample=1)
    seq = os.path.join(root, "sequences", "00")
    frames = [
        (formats.read_image(os.path.join(seq, "image_2", f"{i:06d}.png")),
         formats.read_image(os.path.join(seq, "image_3", f"{i:06d}.png")))
        for i in range(N_FRAMES)
    ]
    rig = odometry.StereoRig.from_projections(gt.projections[2], gt.projections[3])
    return gt, frames, rig


@pytest.fixture(scope="module")
def trajectories(kitti):
    gt, frames, rig = kitti
    out = {}
    for d in (baselines.ORB(), baselines.SIFT()):
        out[d.name] = odometry.run(frames, rig, d)
    return out


def _pose(yaw: float, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    m[:3, 3] = t
    return m


# ------------------------------------------------------------------------------- geometry


def test_rig_refuses_non_finite_and_implausible_values(kitti):
    gt, _, rig = kitti
    with pytest.raises(ValueError, match="baseline nan m is outside the plausible"):
        odometry.StereoRig(rig.K, float("nan"), rig.left_from_reference)
    with pytest.raises(ValueError, match="K must be finite"):
        odometry.StereoRig(np.full((3, 3), np.nan), 0.5, np.eye(4))
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(ValueError, match="left_from_reference is not rigid"):
        odometry.StereoRig(rig.K, 0.5, shear)
    # A calibration whose baseline is 1e12 px (f * b) gives a rig of 4e9 m: refused, not used.
    p_right = gt.projections[2].copy()
    p_right[0, 3] -= 1e12
    with pytest.raises(ValueError, match="outside the plausible 0.001..10 m"):
        odometry.StereoRig.from_projections(gt.projections[2], p_right)
    with pytest.raises(ValueError, match="finite"):
        odometry.StereoRig.from_projections(gt.projections[2], np.full((3, 4), np.nan))
    singular = np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match="upper triangular"):  # was numpy's LinAlgError
        odometry.StereoRig.from_projections(singular, singular)


def test_rig_from_kitti_projections(kitti):
    gt, _, rig = kitti
    assert rig.baseline == pytest.approx(CAMERA_T[2][0] - CAMERA_T[3][0], abs=1e-9)
    np.testing.assert_allclose(rig.left_from_reference[:3, 3], CAMERA_T[2], atol=1e-9)
    np.testing.assert_allclose(rig.K, gt.projections[0][:, :3])
    with pytest.raises(ValueError, match="not to the right"):
        odometry.StereoRig.from_projections(gt.projections[3], gt.projections[2])


def test_triangulate_equals_opencv():
    rng = np.random.default_rng(0)
    k = np.array([[300.0, 0, 160.5], [0, 310.0, 48.2], [0, 0, 1]])
    b = 0.54
    xyz = np.stack([rng.uniform(-5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(3, 40, 50)], axis=1)
    p_l = k @ np.hstack([np.eye(3), np.zeros((3, 1))])
    p_r = k @ np.hstack([np.eye(3), [[-b], [0], [0]]])
    proj = lambda p: (xyz @ p[:, :3].T + p[:, 3])[:, :2] / (xyz @ p[:, :3].T + p[:, 3])[:, 2:]  # noqa: E731
    left, right = proj(p_l), proj(p_r)
    right[:, 0] += rng.normal(0, 0.3, 50)  # disparity noise: still on the same row
    ours = odometry.triangulate(left, right, k, b)
    h = cv2.triangulatePoints(p_l, p_r, left.T, right.T)
    np.testing.assert_allclose(ours, (h[:3] / h[3]).T, rtol=1e-6, atol=1e-8)
    assert np.all(np.isnan(odometry.triangulate(left[:1], left[:1] + [1.0, 0], k, b)))  # d < 0


def test_change_frame_gives_the_colour_camera_poses(kitti):
    gt, _, rig = kitti
    # cam2's pose, built from its centre in the world: R_i (-t2) + c_i, orientation R_i.
    cam2 = np.tile(np.eye(4), (N_FRAMES, 1, 1))
    cam2[:, :3, :3] = gt.poses[:, :3, :3]
    cam2[:, :3, 3] = gt.poses[:, :3, :3] @ -np.array(CAMERA_T[2]) + gt.poses[:, :3, 3]
    cam2 = np.linalg.inv(cam2[0]) @ cam2
    ours = odometry.change_frame(gt.poses, np.linalg.inv(rig.left_from_reference))
    np.testing.assert_allclose(ours, cam2, atol=1e-12)
    np.testing.assert_allclose(odometry.change_frame(ours, rig.left_from_reference), gt.poses, atol=1e-12)


# -------------------------------------------------------------------------------- metrics


def test_kitti_errors_hand_computed():
    """A straight 300 m line, 1 m per frame. Segments end at the first frame *beyond* L, so
    they span L + 1 m; from every 10th frame, L = 100 fits 20 times (first frames 0..190) and
    L = 200 10 times (0..90)."""
    gt = np.stack([_pose(0.0, [0, 0, float(i)]) for i in range(301)])
    n100, n200 = 20, 10
    # Translation 2 % too long: the error of a segment is 0.02 (L + 1) m.
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    r = odometry.kitti_errors(gt, est, lengths=(100.0, 200.0))
    want_t = (n100 * 0.02 * 101 / 100 + n200 * 0.02 * 201 / 200) / (n100 + n200)
    assert r["segments"] == n100 + n200
    assert r["t_err_pct"] == pytest.approx(100 * want_t, rel=1e-9)
    assert r["r_err_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    # A yaw drift of 0.001 rad per frame, positions exact: rotation error 0.001 (L + 1) rad.
    est = np.stack([_pose(0.001 * i, [0, 0, float(i)]) for i in range(301)])
    r = odometry.kitti_errors(gt, est, lengths=(100.0, 200.0))
    want_r = (n100 * 0.001 * 101 / 100 + n200 * 0.001 * 201 / 200) / (n100 + n200)
    assert r["r_err_deg_per_100m"] == pytest.approx(np.degrees(want_r) * 100, rel=1e-9)
    # The devkit's default lengths on a 300 m sequence: 100 and 200 only, from the same frames.
    assert odometry.kitti_errors(gt, est)["segments"] == n100 + n200
    assert odometry.kitti_errors(gt[:50], est[:50]) is None  # shorter than 100 m


def test_kitti_errors_refuse_non_finite_and_non_rigid_poses():
    gt = np.stack([_pose(0.0, [0, 0, float(i)]) for i in range(40)])
    assert odometry.kitti_errors(gt, gt, lengths=(10.0,))["t_err_pct"] == 0.0
    nan = gt.copy()
    nan[25, 0, 3] = np.nan  # would drop every segment through frame 25
    scaled = gt.copy()
    scaled[7, :3, :3] *= 3.0
    sheared = gt.copy()
    sheared[3, 0, 1] = 0.4
    for est, truth, message in [
        (nan, gt, r"est_poses\[25\] is not finite"),
        (gt, nan, r"gt_poses\[25\] is not finite"),
        (scaled, gt, r"est_poses\[7\] is not rigid: its rotation is scaled or sheared"),
        (gt, sheared, r"gt_poses\[3\] is not rigid"),
    ]:
        with pytest.raises(ValueError, match=message):
            odometry.kitti_errors(truth, est, lengths=(10.0,))
    with pytest.raises(ValueError, match="lengths must be finite and positive"):
        odometry.kitti_errors(gt, gt, lengths=(float("nan"),))
    with pytest.raises(ValueError, match="lengths must be finite and positive"):
        odometry.kitti_errors(gt, gt, lengths=(float("inf"),))


def test_evo_errors_are_na_with_the_reason_where_no_alignment_exists():
    """Two frames, a straight or a static path: evo's Umeyama alignment is degenerate, so APE
    is NA with the reason; RPE, which needs no alignment, is still computed."""
    pytest.importorskip("evo")
    from eval.odometry import evo_errors

    straight = np.stack([_pose(0.0, [0, 0, float(i)]) for i in range(6)])
    static = np.stack([np.eye(4)] * 6)
    for gt, est in ((straight[:2], straight[:2]), (straight, straight), (straight, static)):
        values, reasons = evo_errors(gt, est)
        assert values["ape_rmse_m"] is None and "no SE(3) alignment" in reasons["ape_rmse_m"]
        assert set(reasons) == {"ape_rmse_m"} and np.isfinite(values["rpe_trans_m"])
    assert evo_errors(straight, static)[0]["rpe_trans_m"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"estimated poses\[2\] is not finite"):
        bad = straight.copy()
        bad[2, 1, 3] = np.inf
        evo_errors(straight, bad)


def test_evo_errors_hand_computed():
    """A planar arc (constant 1 m steps, fixed orientation), positions 10 % too far from the
    start. The best rigid alignment of 1.1 p onto p keeps the rotation (their covariance is
    symmetric positive) and shifts by the mean difference, leaving 0.1 (p - mean p); every step
    is 0.1 m too long."""
    pytest.importorskip("evo")
    from eval.odometry import evo_errors

    theta = np.arange(21) * 0.05
    radius = 1.0 / (2 * np.sin(0.025))  # chord of 0.05 rad = 1 m
    p = np.stack([radius * np.sin(theta), np.zeros_like(theta), radius * (1 - np.cos(theta))], axis=1)
    gt = np.stack([_pose(0.0, v) for v in p])
    est = np.stack([_pose(0.0, 1.1 * v) for v in p])
    e, reasons = evo_errors(gt, est)
    assert reasons == {}
    want_ape = 0.1 * np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))
    assert e["ape_rmse_m"] == pytest.approx(want_ape, rel=1e-7)
    assert e["rpe_trans_m"] == pytest.approx(0.1, rel=1e-7)
    assert e["rpe_rot_deg"] == pytest.approx(0.0, abs=1e-6)


# ---------------------------------------------------------------------------- the pipeline


def test_subpixel_refinement_finds_a_known_corner():
    """A checkerboard corner at (20.3, 15.6), rendered with 8x8 supersampling: the refined
    position is within 0.1 px of it; a point on a flat area stays where it was."""
    s = 8
    ys, xs = (np.mgrid[0 : 32 * s, 0 : 40 * s] + 0.5) / s - 0.5
    board = ((xs > 20.3) ^ (ys > 15.6)).astype(np.float32)
    image = board.reshape(32, s, 40, s).mean(axis=(1, 3))
    image = cv2.GaussianBlur(image, (0, 0), 0.8)
    refined = odometry._refine_subpixel(image, np.array([[20.0, 16.0], [5.0, 5.0]], np.float32))
    assert np.linalg.norm(refined[0] - [20.3, 15.6]) < 0.1
    np.testing.assert_array_equal(refined[1], [5.0, 5.0])


def _ape_aligned(gt, est):
    """Position RMSE after the best rigid alignment (Kabsch on the positions), by hand."""
    a, b = est[:, :3, 3], gt[:, :3, 3]
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ d @ u.T
    residual = (a - ca) @ r.T + cb - b
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


@pytest.mark.parametrize("name", ["ORB", "SIFT"])
def test_vo_recovers_the_synthetic_trajectory(kitti, trajectories, name):
    gt, _, rig = kitti
    traj = trajectories[name]
    est = odometry.change_frame(traj.poses, rig.left_from_reference)
    assert traj.tracked.all() and traj.inliers[1:].min() >= 20
    steps_gt = np.linalg.norm(np.diff(gt.poses[:, :3, 3], axis=0), axis=1)
    steps_est = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    # 0.8 m per frame; each step within 5 cm, and the whole path within 5 cm after alignment.
    np.testing.assert_allclose(steps_est, steps_gt, atol=0.05)
    assert _ape_aligned(gt.poses, est) < 0.05
    assert set(traj.timings) == {"detect", "describe", "match", "pose", "total"}


def test_dense_describer_window_refinement_and_lost_frames(kitti, trajectories):
    """A dense descriptor (raw 7x7 patches, no network to compile) through DenseDescriber, with
    the 2-frame refinement; a blank frame is not tracked and keeps the previous motion."""
    gt, frames, rig = kitti
    patches = baselines.Patches()
    dense = odometry.DenseDescriber(lambda im: patches.dense(im)[0], name="patches")
    traj = odometry.run(frames[:4], rig, dense, odometry.VOConfig(window=2))
    est = odometry.change_frame(traj.poses, rig.left_from_reference)
    assert traj.tracked.all()
    assert _ape_aligned(gt.poses[:4], est) < 0.05
    blank = (np.zeros_like(frames[0][0]), np.zeros_like(frames[0][1]))
    lost = odometry.run([frames[0], frames[1], blank], rig, baselines.ORB())
    assert lost.tracked.tolist() == [True, True, False]
    motion = np.linalg.inv(lost.poses[0]) @ lost.poses[1]
    np.testing.assert_allclose(lost.poses[2], lost.poses[1] @ motion, atol=1e-12)
    with pytest.raises(ValueError, match="detector"):
        odometry.VOConfig(detector="fast")


def test_run_and_config_refuse_bad_frames_and_unbounded_settings(kitti):
    gt, frames, rig = kitti
    small = (frames[1][0][:80], frames[1][1][:80])
    with pytest.raises(ValueError, match="frame 1 is 80x320 but frame 0 is 96x320"):
        odometry.run([frames[0], small], rig, baselines.ORB())
    with pytest.raises(ValueError, match="frame 0: left .* and right .* differ in size"):
        odometry.run([(frames[0][0], frames[0][1][:, :300])], rig, baselines.ORB())
    nan = frames[0][0].copy()
    nan[3, 4, 0] = np.nan
    with pytest.raises(ValueError, match="frame 0: left image has non-finite pixels"):
        odometry.run([(nan, frames[0][1])], rig, baselines.ORB())
    with pytest.raises(ValueError, match=f"max_keypoints must be an integer 8..{odometry.MAX_KEYPOINTS}"):
        odometry.VOConfig(max_keypoints=100_000_000)
    with pytest.raises(ValueError, match="window must be an integer 1..20"):
        odometry.VOConfig(window=10**6)
    with pytest.raises(ValueError, match="ransac_threshold must be a finite number"):
        odometry.VOConfig(ransac_threshold=float("nan"))


# ---------------------------------------------------------------------------- the program


def _copy(root, dest, *, drop=(), poses=True, drop_last_of=None, cameras=(2, 3)):
    src = os.path.join(root, "sequences", "00")
    dst = os.path.join(dest, "sequences", "00")
    os.makedirs(dst)
    shutil.copy(os.path.join(src, "calib.txt"), dst)
    for cam in cameras:
        if f"image_{cam}" not in drop:
            shutil.copytree(os.path.join(src, f"image_{cam}"), os.path.join(dst, f"image_{cam}"))
    if drop_last_of:
        folder = os.path.join(dst, drop_last_of)
        os.remove(os.path.join(folder, sorted(os.listdir(folder))[-1]))
    if poses:
        shutil.copytree(os.path.join(root, "poses"), os.path.join(dest, "poses"))
    return dest


def test_program_writes_metrics_table_plot_and_trajectories(kitti, tmp_path, capsys):
    pytest.importorskip("evo")
    from eval.odometry import main

    gt, _, _ = kitti
    out = tmp_path / "out"
    assert main([
        "--kitti-root", gt.root, "--sequences", "00", "--frames", "4", "--segment-lengths", "1,2",
        "--out", str(out),
    ]) == 0
    res = json.loads((out / "odometry.json").read_text())["results"]
    assert set(res) == {"ORB", "SIFT"}
    for name in res:
        r = res[name]["00"]
        assert r["frames"] == 4 and r["tracked_frames"] == 4
        # 0.8 m steps seen at 96x320 px (1 px of disparity is ~10 % of the depth at 10 m)
        assert 0 < r["ape_rmse_m"] < 0.05 and 0 < r["rpe_trans_m"] < 0.1 and r["rpe_rot_deg"] < 0.5
        written = formats.read_kitti_poses(out / "trajectories" / f"{name}_00.txt")
        assert written.shape == (4, 4, 4)
        k = odometry.kitti_errors(gt.poses[:4], written, lengths=(1.0, 2.0))
        assert 0 < r["kitti_t_err_pct"] < 10
        assert r["kitti_t_err_pct"] == pytest.approx(k["t_err_pct"], rel=1e-6)
        assert r["kitti_r_err_deg_per_100m"] == pytest.approx(k["r_err_deg_per_100m"], rel=1e-6)
    assert "| ORB | 00 | 4 | 4 |" in (out / "odometry.md").read_text()
    assert (out / "odometry_00.png").read_bytes()[:4] == b"\x89PNG"
    # Without poses, and only the grey cameras: trajectories from cameras 0 and 1, no metrics,
    # and a note.
    bare = _copy(gt.root, tmp_path / "bare", poses=False, cameras=(0, 1))
    capsys.readouterr()
    assert main(["--kitti-root", str(bare), "--frames", "3", "--out", str(tmp_path / "o3")]) == 0
    err = capsys.readouterr().err
    assert "has no poses file" in err
    info = json.loads((tmp_path / "o3" / "odometry.json").read_text())
    assert info["sequences"]["00"]["cameras"] == [0, 1] and info["sequences"]["00"]["poses"] is False
    assert info["sequences"]["00"]["baseline_m"] == pytest.approx(0.537)
    r = info["results"]["ORB"]["00"]
    assert r["ape_rmse_m"] is None and r["kitti_t_err_pct"] is None and r["tracked_frames"] == 3


@pytest.mark.parametrize("case", ["no camera", "counts", "model", "cameras"])
def test_program_bad_input_is_one_line_exit_2_nothing_written(kitti, tmp_path, capsys, case):
    from eval.odometry import main

    gt, _, _ = kitti
    root, extra = gt.root, []
    if case == "no camera":
        root = _copy(gt.root, tmp_path / "k", drop=("image_3",))
    elif case == "counts":
        root = _copy(gt.root, tmp_path / "k", drop_last_of="image_3")
    elif case == "model":
        extra = [str(tmp_path / "no_such_run")]
    else:
        extra = ["--cameras", "2,2"]
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["--kitti-root", str(root), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m eval.odometry: error:") and "\n" not in err
    assert {"no camera": "missing camera folders", "counts": "has 5 images but image_3 has 4",
            "model": "no such run", "cameras": "--cameras"}[case] in err
    assert not out.exists()


def _bad_root(gt, tmp_path, case):
    """A copy of the synthetic sequence broken as ``case`` says, or extra arguments."""
    root = _copy(gt.root, tmp_path / "k")
    seq = os.path.join(root, "sequences", "00")
    if case == "calib not utf-8":
        with open(os.path.join(seq, "calib.txt"), "rb+") as f:
            f.write(b"\xff\xfe")
    elif case == "poses not utf-8":
        with open(os.path.join(root, "poses", "00.txt"), "rb+") as f:
            f.write(b"\xe9")
    elif case == "left and right sizes":
        image = formats.read_image(os.path.join(seq, "image_3", "000000.png"))
        formats.write_image(os.path.join(seq, "image_3", "000000.png"), image[:, :300])
    elif case == "a frame of another size":
        for cam in (2, 3):
            image = formats.read_image(os.path.join(seq, f"image_{cam}", "000003.png"))
            formats.write_image(os.path.join(seq, f"image_{cam}", "000003.png"), image[:90])
    elif case == "baseline 1e12 px":
        calib = formats.read_kitti_calib(os.path.join(seq, "calib.txt"))
        p = [calib[f"P{k}"] for k in range(4)]
        p[3][0, 3] -= 1e12
        formats.write_kitti_calib(os.path.join(seq, "calib.txt"), p, calib["Tr"])
    return root


@pytest.mark.parametrize("case, extra, message", [
    ("calib not utf-8", [], "calib.txt: not a text file (byte b'\\xff' at offset 0 is not UTF-8)"),
    ("poses not utf-8", [], "00.txt: not a text file (byte b'\\xe9' at offset 0 is not UTF-8)"),
    ("left and right sizes", [], "is 96x320 but"),
    ("a frame of another size", [], "000003.png is 90x320 but"),
    ("baseline 1e12 px", [], "outside the plausible 0.001..10 m"),
    ("", ["--max-keypoints", "100000000"], "--max-keypoints must be 8..20000"),
    ("", ["--window", "100000"], "--window must be 1..20"),
    ("", ["--segment-lengths", "nan"], "--segment-lengths must be finite positive"),
    ("", ["--segment-lengths", "100,inf"], "--segment-lengths must be finite positive"),
    ("", ["--ransac-threshold", "inf"], "--ransac-threshold must be a finite number"),
    ("", ["--sequences", "00", "00"], "names a sequence twice"),
    ("", ["--sequences", "../00"], "not a plain sequence name"),
    ("", ["ORB=random:4"], "two methods are labelled 'ORB'"),
    ("", ["a b=random:4", "a_b=random:4", "--no-random-init"], "name one file trajectories/a_b_<seq>.txt"),
])
def test_program_refuses_before_running_anything(kitti, tmp_path, capsys, monkeypatch, case, extra, message):
    """Each refusal is one line, exit 2, before any method runs (the VO is never called) and
    with nothing written."""
    from eval import odometry as program

    gt, _, _ = kitti
    root = _bad_root(gt, tmp_path, case) if case else gt.root
    monkeypatch.setattr(program.odometry, "run", lambda *a, **k: pytest.fail("a method ran"))
    out = tmp_path / "out"
    capsys.readouterr()
    assert program.main(["--kitti-root", str(root), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m eval.odometry: error:") and "\n" not in err
    assert message in err, err
    assert not out.exists()


def test_program_refuses_an_out_that_cannot_be_written_before_running(kitti, tmp_path, capsys, monkeypatch):
    from eval import odometry as program

    gt, _, _ = kitti
    monkeypatch.setattr(program.odometry, "run", lambda *a, **k: pytest.fail("a method ran"))
    blocker = tmp_path / "file"
    blocker.write_text("the user's file")
    trajectories_file = tmp_path / "o2"
    (trajectories_file / "odometry.json").mkdir(parents=True)
    for out, message in [(blocker / "out", "is a file"), (trajectories_file, "odometry.json is a folder")]:
        assert program.main(["--kitti-root", gt.root, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, err
    assert blocker.read_text() == "the user's file"
    assert "8..20000" in program.build_parser().format_help()  # the bound is stated


def test_program_degrades_per_method(kitti, tmp_path, capsys, monkeypatch):
    """A static ground truth (no SE(3) alignment: APE NA, RPE computed), a sequence of black
    images (every method lost: APE NA) and a method that raises: each is NA with its reason in
    that row only; every other number and file is written."""
    pytest.importorskip("evo")
    from eval import odometry as program

    gt, _, _ = kitti
    root = _copy(gt.root, tmp_path / "k")
    formats.write_kitti_poses(os.path.join(root, "poses", "00.txt"), np.tile(np.eye(4), (N_FRAMES, 1, 1)))
    dark = os.path.join(root, "sequences", "01")
    shutil.copytree(os.path.join(root, "sequences", "00"), dark)
    for cam in (2, 3):
        for name in os.listdir(os.path.join(dark, f"image_{cam}")):
            formats.write_image(os.path.join(dark, f"image_{cam}", name), np.zeros((96, 320, 3), np.float32))
    shutil.copy(os.path.join(gt.root, "poses", "00.txt"), os.path.join(root, "poses", "01.txt"))

    class Broken:
        name, binary = "broken", False

        def describe(self, image, points):
            raise ValueError("this descriptor cannot")

    real = program._describers
    monkeypatch.setattr(program, "_describers", lambda args, models: [Broken()] + real(args, models))
    out = tmp_path / "out"
    assert program.main(["--kitti-root", str(root), "--sequences", "00", "01", "--frames", "3",
                         "--segment-lengths", "1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "broken 00: failed (ValueError: this descriptor cannot)" in err
    res = json.loads((out / "odometry.json").read_text())["results"]
    assert res["broken"]["00"]["ape_rmse_m"] is None and "cannot" in res["broken"]["00"]["na_reasons"]["ape_rmse_m"]
    for name in ("ORB", "SIFT"):
        static, lost = res[name]["00"], res[name]["01"]
        assert static["ape_rmse_m"] is None and "no SE(3) alignment" in static["na_reasons"]["ape_rmse_m"]
        assert static["rpe_trans_m"] > 0.5  # the estimate moves 0.8 m per frame, the truth not
        assert lost["tracked_frames"] == 1 and lost["ape_rmse_m"] is None
        assert "no SE(3) alignment" in lost["na_reasons"]["ape_rmse_m"]
        for seq in ("00", "01"):
            assert formats.read_kitti_poses(out / "trajectories" / f"{name}_{seq}.txt").shape == (3, 4, 4)
    assert not (out / "trajectories" / "broken_00.txt").exists()
    assert "| broken | 00 | 3 | NA |" in (out / "odometry.md").read_text()
    assert not [p for p in out.rglob("*") if "partial" in p.name]
