"""KITTI odometry reader on a synthetic sequence with exactly known geometry."""

import os
import shutil

import numpy as np
import pytest

from sand_jax.data.kitti import KittiOdometry
from sand_jax.data.pipeline import Pipeline
from sand_jax.data.record import DataError
from sand_jax.data.synthetic import write_synthetic_kitti


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    return write_synthetic_kitti(root, n_frames=5, image_hw=(96, 320), seed=0, supersample=1)


def true_match(gt, cam, i, j, c1):
    """Ground truth by ray casting: the surface seen at c1 from frame i, projected into j.

    Returns ``(c2_true (N, 2), visible_in_j (N,))``. Written from the scene description
    (camera k at frame f sits at pose_f (-t_k) with cam0's orientation, P_k = K [I | t_k]).
    """
    p = gt.projections[cam]
    k = p[:, :3]
    t = np.linalg.solve(k, p[:, 3])
    rays = np.concatenate([c1, np.ones((len(c1), 1))], axis=1) @ np.linalg.inv(k).T
    dirs = rays @ gt.poses[i][:3, :3].T
    centre_i = gt.poses[i][:3, :3] @ -t + gt.poses[i][:3, 3]
    dist, _, _ = gt.scene.cast(centre_i, dirs)
    world = centre_i + dist[:, None] * dirs
    in_j = (world - gt.poses[j][:3, 3]) @ gt.poses[j][:3, :3]  # R^T (p - c)
    hom = (in_j + t) @ k.T
    c2 = hom[:, :2] / hom[:, 2:]
    centre_j = gt.poses[j][:3, :3] @ -t + gt.poses[j][:3, 3]
    reach, _, _ = gt.scene.cast(centre_j, world - centre_j)  # 1 when nothing is in between.
    return c2, reach > 1 - 1e-4


def wrong_matches(gt, source, cam):
    bad = total = 0
    for index in range(len(source)):
        rec = source.get(0, index)
        _, i, j = source.pair(index)
        m = rec.matches[rec.valid].astype(np.float64)
        c2, visible = true_match(gt, cam, i, j, m[:, :2])
        bad += int(((np.linalg.norm(c2 - m[:, 2:], axis=1) > 0.5) | ~visible).sum())
        total += len(m)
    return bad, total


def test_correspondences_are_true_and_occluded_points_are_dropped(synth):
    source = KittiOdometry(synth.root, camera=2, frame_gap=(1, 3), n_positives=60000)
    assert len(source) == 4 + 3 + 2  # Pairs (i, i + g), g in 1..3, over 5 frames.
    bad, total = wrong_matches(synth, source, cam=2)
    assert bad == 0 and total > 9 * 1500
    # The scene does hide lidar points: without the occlusion test some matches are wrong.
    naive = KittiOdometry(synth.root, camera=2, frame_gap=(1, 3), n_positives=60000,
                          occlusion_radius=None)
    bad_naive, total_naive = wrong_matches(synth, naive, cam=2)
    assert bad_naive > 100 and total_naive > total


def test_grey_camera_and_photo_consistency(synth):
    source = KittiOdometry(synth.root, camera=0, frame_gap=(1, 1), n_positives=5000)
    rec = source.get(0, 0)
    assert rec.image1.shape == (96, 320, 3)
    np.testing.assert_array_equal(rec.image1[..., 0], rec.image1[..., 2])  # Grey replicated.
    m = rec.matches[rec.valid].astype(np.float64)
    c2, visible = true_match(synth, 0, 0, 1, m[:, :2])
    assert visible.all() and np.abs(c2 - m[:, 2:]).max() < 0.5
    # Images agree with the geometry: colours at matched points are close (nearest pixel).
    colour = KittiOdometry(synth.root, frame_gap=(1, 1), n_positives=5000).get(0, 0)
    mc = colour.matches[colour.valid]
    a = colour.image1[np.round(mc[:, 1]).astype(int), np.round(mc[:, 0]).astype(int)]
    b = colour.image2[np.round(mc[:, 3]).astype(int), np.round(mc[:, 2]).astype(int)]
    shuffled = b[np.random.default_rng(0).permutation(len(b))]
    assert np.abs(a - b).mean() < 0.5 * np.abs(a - shuffled).mean()


def test_crop_and_determinism(synth):
    source = KittiOdometry(synth.root, crop_hw=(64, 128), n_positives=256, min_positives=32)
    a, b = source.get(4, 3), source.get(4, 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a.image1.shape == (64, 128, 3) and a.valid.sum() >= 32
    m = a.matches[a.valid]
    assert m[:, [0, 2]].max() <= 127 and m[:, [1, 3]].max() <= 63 and m.min() >= 0
    with pytest.raises(DataError, match="does not fit"):
        KittiOdometry(synth.root, crop_hw=(200, 128)).get(0, 0)


@pytest.fixture
def broken(synth, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(synth.root, root)
    return root


def seq(root, *parts):
    return os.path.join(root, "sequences", "00", *parts)


def test_missing_image_is_a_count_mismatch_naming_the_folders(broken):
    os.remove(seq(broken, "image_2", "000004.png"))
    with pytest.raises(DataError, match=r"image_2 has 4 images but .*velodyne has 5 scans"):
        KittiOdometry(broken)


def test_missing_poses(broken):
    os.remove(os.path.join(broken, "poses", "00.txt"))
    with pytest.raises(DataError, match=r"sequence 00 has no poses .*poses/00.txt"):
        KittiOdometry(broken)


def test_pose_count_mismatch(broken):
    path = os.path.join(broken, "poses", "00.txt")
    lines = open(path).read().splitlines()
    open(path, "w").write("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError, match=r"00.txt has 4 poses for 5 frames"):
        KittiOdometry(broken)


def test_calib_without_tr(broken):
    path = seq(broken, "calib.txt")
    lines = [ln for ln in open(path).read().splitlines() if not ln.startswith("Tr")]
    open(path, "w").write("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"calib.txt: calibration lacks Tr"):
        KittiOdometry(broken)


def test_missing_times_and_root(broken, tmp_path):
    os.remove(seq(broken, "times.txt"))
    with pytest.raises(DataError, match=r"missing file: .*times.txt"):
        KittiOdometry(broken)
    with pytest.raises(DataError, match="missing KITTI root"):
        KittiOdometry(tmp_path / "nowhere")
    with pytest.raises(DataError, match=r"missing sequence folder: .*sequences/07"):
        KittiOdometry(broken, sequences=("07",))


def test_corrupt_files_mid_run_are_named_and_skipped_by_the_pipeline(broken):
    source = KittiOdometry(broken, frame_gap=(1, 1), n_positives=128)
    scan = seq(broken, "velodyne", "000000.bin")
    with open(scan, "r+b") as f:
        f.truncate(os.path.getsize(scan) - 6)
    with pytest.raises(DataError, match=r"000000.bin.*16-byte"):
        source.get(0, 0)
    with open(seq(broken, "image_2", "000004.png"), "wb") as f:
        f.write(b"not a png")
    with pytest.raises(DataError, match=r"000004.png"):
        source.get(0, 3)
    with Pipeline(source, seed=0, batch_size=4, prefetch=0, stop=1) as loader:
        _, batch, stats = next(loader)
    # Pairs 0 (0->1) and 3 (3->4) read a broken file and are replaced; 1 and 2 are fine.
    assert stats["skipped_corrupt"] >= 2 and batch["image1"].shape == (4, 96, 320, 3)
    assert batch["index"][1:3].tolist() == [1, 2]
    assert set(batch["index"][[0, 3]] % 4) <= {1, 2}
