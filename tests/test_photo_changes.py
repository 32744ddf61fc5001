"""The photographic changes of homography pairs (tilt, illumination), photo folders for
``--photos DIR``, validation domains and the selection by the worst domain."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sand_jax.data import homography
from sand_jax.data.homography import EXTRA_STREAM, HomographyPairs, illumination_change, tilt_homography
from sand_jax.data.photos import load_photo, load_photo_folder, resolve_photos
from sand_jax.data.record import DataError
from sand_jax.data.sources import build_source
from train import config as config_lib
from train import data as data_lib
from train import pretrained as pretrained_cli


def _ray_traced_tilt(u: np.ndarray, hw, tilt_deg, axis_deg, fov_deg=60.0) -> np.ndarray:
    """Pixels ``u`` (N, 2) of the fronto-parallel view, traced through 3-D: the ray hits the
    plane Z = f, the plane point turns about the in-plane axis through (0, 0, f), and is
    projected again (SciPy's rotation, not the module's Rodrigues formula)."""
    h, w = hw
    f = (w / 2) / math.tan(math.radians(fov_deg) / 2)
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    rays = np.concatenate([(u - c) / f, np.ones((len(u), 1))], axis=1)
    x = rays * f  # Z = f
    axis = np.array([math.cos(math.radians(axis_deg)), math.sin(math.radians(axis_deg)), 0.0])
    rot = Rotation.from_rotvec(axis * math.radians(tilt_deg)).as_matrix()
    p = np.array([0.0, 0.0, f])
    x2 = (x - p) @ rot.T + p
    return x2[:, :2] / x2[:, 2:] * f + c


@pytest.mark.parametrize("tilt,axis", [(0.0, 10.0), (30.0, 0.0), (60.0, 73.0), (45.0, 160.0)])
def test_tilt_homography_is_the_ray_traced_view(tilt, axis):
    hw = (120, 200)
    u = np.random.default_rng(0).uniform([0, 0], [199, 119], size=(50, 2))
    h = tilt_homography(hw, tilt, axis)
    mapped = np.concatenate([u, np.ones((50, 1))], axis=1) @ h.T
    np.testing.assert_allclose(mapped[:, :2] / mapped[:, 2:], _ray_traced_tilt(u, hw, tilt, axis), atol=1e-6)


def test_tilt_homography_refuses_edge_on():
    with pytest.raises(ValueError, match="tilt_deg"):
        tilt_homography((10, 10), 90.0, 0.0)


def test_illumination_change_is_the_formula():
    image = np.random.default_rng(1).uniform(0.05, 0.95, size=(40, 60, 3)).astype(np.float32)
    for seed in range(20):  # a draw without JPEG: the formula alone
        probe = np.random.default_rng(seed)
        gamma, gain = 2.0 ** probe.uniform(-0.5, 0.5), 2.0 ** probe.uniform(-0.3, 0.3, size=3)
        coarse = probe.uniform(-1, 1, size=(3, 3)).astype(np.float32)
        jpeg = probe.uniform() < 0.5
        if not jpeg:
            break
    s = 0.7
    field = np.clip(cv2.resize(coarse, (60, 40), interpolation=cv2.INTER_CUBIC), -1, 1)
    expected = np.clip(image * gain ** s * 2.0 ** (0.5 * s * field)[..., None], 0, 1) ** (gamma ** s)
    out = illumination_change(np.random.default_rng(seed), image, s)
    assert out.dtype == np.float32 and out.shape == image.shape
    np.testing.assert_allclose(out, expected, atol=2e-6)
    np.testing.assert_array_equal(illumination_change(np.random.default_rng(seed), image, 0.0), image)


def test_new_changes_draw_from_their_own_stream():
    base = dict(crop_hw=(64, 64), n_positives=64, min_positives=0)
    plain = HomographyPairs(["astronaut"], **base).get(3, 1)
    lit = HomographyPairs(["astronaut"], illumination=1.0, **base).get(3, 1)
    tilted = HomographyPairs(["astronaut"], viewpoint_deg=50.0, **base).get(3, 1)
    np.testing.assert_array_equal(lit.matches, plain.matches)  # same geometry, other images
    assert not np.array_equal(lit.image1, plain.image1)
    assert not np.array_equal(tilted.matches, plain.matches)
    assert EXTRA_STREAM != 0


def test_tilted_pairs_match_through_the_composed_homography():
    source = HomographyPairs(["astronaut"], crop_hw=(96, 96), n_positives=128, viewpoint_deg=60.0,
                             max_rotation_deg=45, scale_range=(0.5, 2.0), min_positives=0)
    record = source.get(0, 2)
    m = record.matches[record.valid]
    # image2 at c2 shows what image1 shows at c1 (no photometric change at strength 0 below)
    quiet = HomographyPairs(["astronaut"], crop_hw=(96, 96), n_positives=128, viewpoint_deg=60.0,
                            max_rotation_deg=45, scale_range=(0.5, 2.0), min_positives=0,
                            brightness=0, contrast=0, noise_std=0, blur_sigma_max=0)
    r = quiet.get(0, 2)
    m = r.matches[r.valid]
    a = cv2.remap(r.image1, m[:, 0:1].astype(np.float32), m[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)
    b = cv2.remap(r.image2, m[:, 2:3].astype(np.float32), m[:, 3:4].astype(np.float32), cv2.INTER_LINEAR)
    assert len(m) > 32 and np.median(np.abs(a - b)) < 0.05
    assert record.matches.shape == r.matches.shape


def test_photo_folder_loads_sorted_and_refuses_held_out(tmp_path):
    a = (np.random.default_rng(0).uniform(0, 255, (30, 40, 3))).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "b.png"), a)
    cv2.imwrite(str(tmp_path / "a.png"), a[:, ::-1])
    (tmp_path / "notes.txt").write_text("not an image")
    names, images = load_photo_folder(tmp_path)
    assert names == (f"{tmp_path.name}/a.png", f"{tmp_path.name}/b.png")
    np.testing.assert_array_equal(images[1], a[:, :, ::-1].astype(np.float32) / 255)  # BGR on disk
    names2, photos = resolve_photos(["astronaut", str(tmp_path)])
    assert names2[0] == "astronaut" and photos[0] == "astronaut" and len(photos) == 3
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="empty: a folder without images"):
        load_photo_folder(empty)
    held = tmp_path / "held"
    held.mkdir()
    cv2.imwrite(str(held / "c.png"), cv2.cvtColor(np.round(load_photo("chelsea") * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    with pytest.raises(ValueError, match="held-out"):
        build_source("photos", photos=(str(held),), crop_hw=(32, 32))


def test_config_stores_folders_absolute_and_checks_the_new_fields(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    c = config_lib.resolve(config_lib.TrainConfig(photos=("train", "./mine"), validation=("photos",),
                                                  validation_photos="mine"))
    assert c.photos == ("train", str(tmp_path / "mine")) and c.validation_photos == str(tmp_path / "mine")
    for bad, flag in [(dict(validation=("photos",)), "validation-photos"),
                      (dict(validation=("scenes", "scenes")), "validation"),
                      (dict(viewpoint_deg=80.0, augment=1.0), "viewpoint-deg"),
                      (dict(scale_range=(2.0, 0.5)), "scale-range"),
                      (dict(scene_photo_fraction=1.5), "scene-photo-fraction")]:
        with pytest.raises(config_lib.ConfigError, match=flag):
            config_lib.resolve(config_lib.TrainConfig(**bad))


def test_validation_sources_are_the_named_domains(tmp_path):
    cv2.imwrite(str(tmp_path / "v.png"), (np.random.default_rng(0).uniform(0, 255, (200, 200, 3))).astype(np.uint8))
    c = config_lib.resolve(config_lib.TrainConfig(validation=("scenes", "stereo", "photos"),
                                                  validation_photos=str(tmp_path), viewpoint_deg=40.0))
    sources = data_lib.validation_sources(c)
    assert list(sources) == ["scenes", "stereo", "photos"]
    assert sources["stereo"].cameras == ("stereo",) and len(sources["scenes"].cameras) == 4
    assert isinstance(sources["photos"], HomographyPairs) and len(sources["photos"]) == 1
    assert sources["photos"].viewpoint_deg == pytest.approx(40.0 * c.augment)


def _metrics(tmp_path, rows):
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return tmp_path


def _auc(g, l):
    return {"global_auc": g, "local_auc": l, "mu_pos": 0.1}


def test_selection_takes_the_step_whose_worst_domain_is_best(tmp_path):
    run = _metrics(tmp_path, [
        {"step": 0, "heldout": {"train": _auc(99, 99), "val_scenes": _auc(90, 80), "val_photos": _auc(95, 90)}},
        {"step": 100, "loss": 1.0},
        {"step": 200, "heldout": {"train": _auc(10, 10), "val_scenes": _auc(96, 90), "val_photos": _auc(88, 84)}},
        {"step": 400, "heldout": {"train": _auc(50, 50), "val_scenes": _auc(99, 99), "val_photos": _auc(87, 84)}},
    ])
    curve = pretrained_cli.validation_curve(run)
    # worst domains by hand: step 0 scenes (85.0), step 200 photos (86.0), step 400 photos (85.5)
    assert {s: (c["worst"], c["score"]) for s, c in curve.items()} == {
        0: ("scenes", 85.0), 200: ("photos", 86.0), 400: ("photos", 85.5)}
    assert pretrained_cli.select_step(curve, [0, 200, 400]) == 200
    assert pretrained_cli.select_step(curve, [0, 400]) == 400


def test_selection_without_domains_uses_the_training_pairs(tmp_path):
    run = _metrics(tmp_path, [
        {"step": 0, "heldout": {"train": _auc(80, 60), "middlebury": _auc(99, 99)}},
        {"step": 50, "heldout": {"train": _auc(85, 70), "middlebury": _auc(10, 10)}},
    ])
    curve = pretrained_cli.validation_curve(run)
    assert curve[50]["score"] == 77.5 and curve[50]["worst"] == "train"
    assert pretrained_cli.select_step(curve, [0, 50]) == 50
