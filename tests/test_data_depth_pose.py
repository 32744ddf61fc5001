"""Depth + pose source on a synthetic RGB-D sequence with exactly known geometry."""

import os
import shutil

import numpy as np
import pytest

from sand_jax.data.depth_pose import DepthPoseSource
from sand_jax.data.record import DataError
from sand_jax.data.synthetic import write_synthetic_depth_pose


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    return write_synthetic_depth_pose(root, n_frames=4, image_hw=(64, 160), supersample=1)


def true_match(gt, i, j, c1):
    """Ray-cast ground truth: ``(c2_true (N, 2), visible_in_j (N,))`` (pinhole, x = K R^T (p - c))."""
    dirs = np.concatenate([c1, np.ones((len(c1), 1))], 1) @ np.linalg.inv(gt.intrinsics[i]).T
    dirs = dirs @ gt.poses[i][:3, :3].T
    centre_i, centre_j = gt.poses[i][:3, 3], gt.poses[j][:3, 3]
    dist, _, _ = gt.scene.cast(centre_i, dirs)
    world = centre_i + dist[:, None] * dirs
    hom = ((world - centre_j) @ gt.poses[j][:3, :3]) @ gt.intrinsics[j].T
    reach, _, _ = gt.scene.cast(centre_j, world - centre_j)
    return hom[:, :2] / hom[:, 2:], reach > 1 - 1e-4


def wrong(gt, source):
    bad = total = 0
    for index in range(len(source)):
        rec = source.get(0, index)
        m = rec.matches[rec.valid].astype(np.float64)
        c2, visible = true_match(gt, *source.pair(index), m[:, :2])
        bad += int(((np.linalg.norm(c2 - m[:, 2:], axis=1) > 0.5) | ~visible).sum())
        total += len(m)
    return bad, total


def test_matches_are_true_and_occlusions_dropped(synth):
    source = DepthPoseSource(synth.root, depth_scale=500, n_positives=50000)
    assert len(source) == 3 + 2 + 1
    bad, total = wrong(synth, source)
    assert bad == 0 and total > 6 * 1000
    naive = DepthPoseSource(synth.root, depth_scale=500, n_positives=50000,
                            occlusion_radius=None, check_target_depth=False)
    bad_naive, _ = wrong(synth, naive)
    assert bad_naive > 100


def test_each_frames_own_intrinsics_are_used(synth, tmp_path):
    root = tmp_path / "shared_k"
    shutil.copytree(synth.root, root)
    k0 = synth.intrinsics[0]
    (root / "intrinsics.txt").write_text(" ".join(map(str, k0.ravel())) + "\n")
    source = DepthPoseSource(root, depth_scale=500, n_positives=50000, occlusion_radius=None,
                             check_target_depth=False, frame_gap=(3, 3))
    rec = source.get(0, 0)
    m = rec.matches[rec.valid].astype(np.float64)
    c2, _ = true_match(synth, 0, 3, m[:, :2])
    # Frame 3's focal length differs by 6 %: using frame 0's K for it misplaces matches.
    assert np.median(np.linalg.norm(c2 - m[:, 2:], axis=1)) > 1.0


def test_npy_depth_and_crop(tmp_path):
    gt = write_synthetic_depth_pose(tmp_path, n_frames=2, image_hw=(48, 96), depth_format="npy",
                                    supersample=1)
    source = DepthPoseSource(gt.root, crop_hw=(32, 64), n_positives=128, min_positives=16)
    rec = source.get(2, 0)
    assert rec.image1.shape == (32, 64, 3) and rec.valid.sum() >= 16
    np.testing.assert_array_equal(rec.matches, source.get(2, 0).matches)


@pytest.fixture
def broken(synth, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(synth.root, root)
    return root


def test_layout_errors_name_the_problem(broken, tmp_path):
    with pytest.raises(DataError, match=r"000000.png: PNG depth needs depth_scale"):
        DepthPoseSource(broken)
    lines = (broken / "poses.txt").read_text().splitlines()
    (broken / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError, match=r"poses.txt has 3 poses for 4 frames"):
        DepthPoseSource(broken, depth_scale=500)
    bad = lines[-1].split()
    bad[0] = "2.0"  # Scales the rotation: not rigid.
    (broken / "poses.txt").write_text("\n".join(lines[:-1] + [" ".join(bad)]) + "\n")
    with pytest.raises(DataError, match=r"poses.txt:5: not a rigid"):
        DepthPoseSource(broken, depth_scale=500)
    os.remove(broken / "intrinsics.txt")
    with pytest.raises(DataError, match=r"missing file: .*intrinsics.txt"):
        DepthPoseSource(broken, depth_scale=500)
    os.remove(broken / "depth" / "000002.png")
    with pytest.raises(DataError, match=r"rgb/000002.png has no depth"):
        DepthPoseSource(broken, depth_scale=500)
    with pytest.raises(DataError, match="missing data root"):
        DepthPoseSource(tmp_path / "nowhere")


def test_intrinsics_line_count_and_depth_size(broken):
    (broken / "intrinsics.txt").write_text("1 2 3 4\n5 6 7 8\n")
    with pytest.raises(DataError, match=r"intrinsics.txt has 2 lines; expected 1 or 4"):
        DepthPoseSource(broken, depth_scale=500)
    (broken / "intrinsics.txt").write_text("100 100 80 32\n")
    np.save(broken / "depth" / "000001.npy", np.ones((5, 5), np.float32))
    os.remove(broken / "depth" / "000001.png")
    source = DepthPoseSource(broken, depth_scale=500)
    with pytest.raises(DataError, match=r"000001.npy: depth of size \(5, 5\)"):
        source.get(0, 0)
