"""HPatches sequences and pairs lists (sand_jax.data.hpatches) and their evaluation in
eval.matching: the reader on sequences written here in the published layout (every malformed
case a one-line DataError naming the file), and the command's MMA, homography accuracy and
matches per pair against a NumPy computation of the same protocol (Shi-Tomasi keypoints, mutual
nearest neighbours, reprojection by the true homography, OpenCV's RANSAC and the corner error),
for the shipped network (pretrained:32D-GL: unlike random:N it needs no compiled
initialisation, the costliest step of a small run), SIFT and ORB."""

import json
import math

import cv2
import numpy as np
import pytest

import sand_jax
from eval import matching as matching_script
from sand_jax.data import hpatches
from sand_jax.data.record import DataError
from sand_jax.evaluation import baselines

HW = (64, 80)  # every image of the end-to-end run: one compiled network
K = 60  # keypoints per image
H_V = {
    2: np.array([[1.05 * math.cos(0.08), -1.05 * math.sin(0.08), 3.0],
                 [1.05 * math.sin(0.08), 1.05 * math.cos(0.08), -2.0], [1e-4, 0.0, 1.0]]),
    3: np.array([[0.95, 0.02, -2.0], [-0.03, 0.97, 2.0], [0.0, 2e-4, 1.0]]),
}


def _texture(seed=0, hw=HW):
    """A colour texture with corners: smooth noise and a few flat rectangles."""
    rng = np.random.default_rng(seed)
    h, w = hw
    base = cv2.resize(rng.uniform(0, 1, (h // 6, w // 6, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(8):
        x, y = rng.integers(0, w - 12), rng.integers(0, h - 12)
        base[y:y + rng.integers(5, 12), x:x + rng.integers(5, 12)] = rng.uniform(0, 1, 3)
    return (np.clip(base, 0, 1) * 255).round().astype(np.uint8)


def _write(path, rgb):
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def _write_h(path, h):
    path.write_text("\n".join(" ".join(f"{v:.10g}" for v in row) for row in h) + "\n")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """i_synth: 1.png, 2.png (the same image: the known answer), 3.jpg (darker, gamma: a
    photometric change); v_synth: 1.ppm and 2.ppm, 3.ppm warped by H_V."""
    root = tmp_path_factory.mktemp("hpatches")
    image = _texture()
    i_seq, v_seq = root / "i_synth", root / "v_synth"
    i_seq.mkdir()
    v_seq.mkdir()
    _write(i_seq / "1.png", image)
    _write(i_seq / "2.png", image)
    _write(i_seq / "3.jpg", (np.clip(0.7 * image / 255.0, 0, 1) ** 1.3 * 255).round().astype(np.uint8))
    for k in (2, 3):
        _write_h(i_seq / f"H_1_{k}", np.eye(3))
    _write(v_seq / "1.ppm", image)
    for k, h in H_V.items():
        _write(v_seq / f"{k}.ppm", cv2.warpPerspective(image, h, (HW[1], HW[0])))
        _write_h(v_seq / f"H_1_{k}", h)
    (root / "notes").mkdir()  # neither i_ nor v_: ignored
    return root


def test_reader_lists_every_pair_1_to_k(root):
    pairs = hpatches.list_hpatches(root)
    assert [p.name for p in pairs] == ["i_synth/1-2", "i_synth/1-3", "v_synth/1-2", "v_synth/1-3"]
    assert [p.group for p in pairs] == ["illumination"] * 2 + ["viewpoint"] * 2
    assert pairs[1].image2.endswith("3.jpg") and pairs[2].image1.endswith("1.ppm")
    np.testing.assert_allclose(pairs[3].homography, H_V[3], rtol=1e-9)
    assert [p.name for p in hpatches.list_hpatches(root / "v_synth")] == ["v_synth/1-2", "v_synth/1-3"]
    assert [p.name for p in hpatches.list_pairs(f"hpatches:root={root}")] == [p.name for p in pairs]
    read = hpatches.read_pair(pairs[2])
    assert read.image1.shape == HW + (3,) and read.image1.dtype == np.float32


def _sequence(tmp_path, files):
    seq = tmp_path / "v_case"
    seq.mkdir()
    image = _texture(1, (24, 32))
    for name, content in files.items():
        path = seq / name
        if content == "image":
            _write(path, image)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return seq


EYE = "1 0 0\n0 1 0\n0 0 1\n"


@pytest.mark.parametrize("files, culprit, message", [
    ({"1.ppm": "image", "2.ppm": "image"}, "H_1_2", "missing homography file"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": "1 0 0\n0 1 0\n0 0\n"}, "H_1_2", "3 rows of 3"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": "1 0 0\n0 x 0\n0 0 1\n"}, "H_1_2", "'x' is not a number"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": b"\xff\xfe\x00\x01"}, "H_1_2", "not a text file"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": "1 0 0\n2 0 0\n0 0 1\n"}, "H_1_2", "singular"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": "1 0 0\n0 1 0\n0 0 inf\n"}, "H_1_2", "non-finite"),
    ({"1.ppm": "image", "2.ppm": "image", "2.png": "image", "H_1_2": EYE}, "v_case", "two files for image 2"),
    ({"1.ppm": "image", "2.ppm": "image", "H_1_2": EYE, "H_1_3": EYE}, "H_1_3", "without its image 3"),
    ({"1.ppm": "image", "H_1_2": EYE}, "H_1_2", "without its image 2"),
    ({"1.ppm": "image"}, "v_case", "at least images 1 and 2"),
    ({"2.ppm": "image", "H_1_2": EYE}, "v_case", "no image 1"),
])
def test_malformed_sequences_are_one_line_errors_naming_the_file(tmp_path, files, culprit, message):
    seq = _sequence(tmp_path, files)
    with pytest.raises(DataError) as e:
        hpatches.list_hpatches(tmp_path)
    text = str(e.value)
    assert message in text and culprit in text and "\n" not in text, text


def test_fewer_images_other_extensions_and_sizes(tmp_path):
    seq = _sequence(tmp_path, {"1.png": "image", "2.jpg": "image", "H_1_2": EYE})
    big = cv2.resize(_texture(1, (24, 32)), (64, 48))
    _write(seq / "2.jpg", big)  # images of one sequence may differ in size
    [pair] = hpatches.list_hpatches(tmp_path)
    read = hpatches.read_pair(pair)
    assert read.image1.shape == (24, 32, 3) and read.image2.shape == (48, 64, 3)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no i_"):
        hpatches.list_hpatches(empty)
    with pytest.raises(DataError, match="not a folder"):
        hpatches.list_hpatches(tmp_path / "nope")


def test_spec_grammar():
    assert hpatches.parse_spec("hpatches:/a/b") == ("hpatches", "/a/b")
    assert hpatches.parse_spec("hpatches:root=/a/b") == ("hpatches", "/a/b")
    assert hpatches.parse_spec("pairs:file=list.txt") == ("pairs", "list.txt")
    for bad, message in [("hpatches:", "empty"), ("hpatches:dir=/a", "unknown option"),
                         ("pairs:root=/a", "unknown option"), ("kitti:/a", "expected hpatches:DIR")]:
        with pytest.raises(DataError, match=message):
            hpatches.parse_spec(bad)


def test_pairs_list(root, tmp_path):
    listing = tmp_path / "pairs.txt"
    h2 = " ".join(f"{v:.10g}" for v in H_V[2].ravel())
    listing.write_text(
        "# image1 image2 homography\n\n"
        f"{root}/v_synth/1.ppm {root}/v_synth/2.ppm {h2}\n"
        f"'{root}/v_synth/1.ppm' {root}/v_synth/3.ppm {root}/v_synth/H_1_3  # a comment\n")
    pairs = hpatches.read_pairs_file(listing)
    assert [p.name for p in pairs] == ["3:2", "4:3"] and {p.group for p in pairs} == {"pairs"}
    np.testing.assert_allclose(pairs[0].homography, H_V[2], rtol=1e-9)
    np.testing.assert_allclose(pairs[1].homography, H_V[3], rtol=1e-9)
    # Relative paths are relative to the list's folder.
    (tmp_path / "a.png").write_bytes((root / "i_synth" / "1.png").read_bytes())
    (tmp_path / "sub").mkdir()
    rel = tmp_path / "sub" / "rel.txt"
    rel.write_text("../a.png ../a.png 1 0 0 0 1 0 0 0 1\n")
    assert hpatches.read_pairs_file(rel)[0].image1 == str(tmp_path / "sub" / ".." / "a.png")
    for text, message in [("../a.png ../b.png 1 0 0 0 1 0 0 0 1\n", "rel.txt:1: missing image"),
                          ("../a.png ../a.png 1 0 0\n", "rel.txt:1: expected"),
                          ("../a.png ../a.png 1 0 0 0 1 0 0 0 q\n", "rel.txt:1: 'q' is not a number"),
                          ("../a.png ../a.png H\n", "missing homography file"),
                          ("# nothing\n", "no pairs")]:
        rel.write_text(text)
        with pytest.raises(DataError, match=message):
            hpatches.read_pairs_file(rel)


# ------------------------------------------------------------- the command against NumPy


def _gray(path):
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)


def _rgb(path):
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0


def _bilinear(dense, pts):
    """Border-clamped bilinear samples (a plain transcription, for the network's descriptors)."""
    h, w, _ = dense.shape
    x, y = np.clip(pts[:, 0], 0, w - 1), np.clip(pts[:, 1], 0, h - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), w - 2), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((dense[y0, x0] * (1 - fx) + dense[y0, x0 + 1] * fx) * (1 - fy)
            + (dense[y0 + 1, x0] * (1 - fx) + dense[y0 + 1, x0 + 1] * fx) * fy)


def _mnn(d1, d2, binary):
    if binary:
        b1, b2 = np.unpackbits(d1, axis=1).astype(int), np.unpackbits(d2, axis=1).astype(int)
        dist = (b1[:, None, :] != b2[None, :, :]).sum(-1)
    else:
        dist = np.linalg.norm(d1[:, None, :].astype(np.float64) - d2[None, :, :], axis=-1)
    fwd, bwd = dist.argmin(1), dist.argmin(0)
    i = np.flatnonzero(bwd[fwd] == np.arange(len(d1)))
    return i, fwd[i]


def _project(h, p):
    q = np.concatenate([p, np.ones((len(p), 1))], axis=1) @ h.T
    return q[:, :2] / q[:, 2:]


def _reference(pair, describe, binary):
    """(errors, corner error) of one pair by the protocol, in NumPy and OpenCV."""
    g1, g2 = _gray(pair.image1), _gray(pair.image2)
    k1 = cv2.goodFeaturesToTrack(g1, K, 0.01, 3.0).reshape(-1, 2).astype(np.float32)
    k2 = cv2.goodFeaturesToTrack(g2, K, 0.01, 3.0).reshape(-1, 2).astype(np.float32)
    i, j = _mnn(describe(pair.image1, k1), describe(pair.image2, k2), binary)
    p1, p2 = k1[i].astype(np.float64), k2[j].astype(np.float64)
    errors = np.linalg.norm(_project(pair.homography, p1) - p2, axis=1)
    corner = math.inf
    if len(i) >= 4:
        cv2.setRNGSeed(0)
        h_est, _ = cv2.findHomography(p1, p2, cv2.RANSAC, 3.0)
        if h_est is not None:
            h, w = g1.shape
            c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
            corner = float(np.linalg.norm(_project(h_est, c) - _project(pair.homography, c), axis=1).mean())
    return errors, corner


@pytest.fixture(scope="module")
def command(root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hp_out")
    listing = tmp / "pairs.txt"
    listing.write_text(f"{root}/v_synth/1.ppm {root}/v_synth/2.ppm {root}/v_synth/H_1_2\n"
                       f"{root}/v_synth/1.ppm {root}/v_synth/3.ppm {root}/v_synth/H_1_3\n")
    out = tmp / "out"
    rc = matching_script.main(["pretrained:32D-GL", "--no-random-init", "--no-middlebury", "--no-homography",
                               "--source", f"hpatches:{root}", "--source", f"pairs:{listing}",
                               "--keypoints", str(K), "--out", str(out)])
    assert rc == 0
    return json.loads((out / "matching.json").read_text()), out


def test_command_matches_the_numpy_protocol(root, command):
    result, out = command
    r = result["sources"][f"hpatches:{root}"]
    assert r["groups"] == {"illumination": {"pairs": 2, "sequences": 1}, "viewpoint": {"pairs": 2, "sequences": 1},
                           "overall": {"pairs": 4, "sequences": 2}}
    variables, config = sand_jax.pretrained.load("32D-GL")
    assert not config.get("l2_normalize")  # the descriptors are the network's output as it is
    describers = {
        "pretrained 32D-GL": (lambda path, k: _bilinear(np.asarray(sand_jax.features(variables, _rgb(path))), k), False),
        "SIFT": (lambda path, k: baselines.SIFT().describe(_rgb(path), k)[0], False),
        "ORB": (lambda path, k: baselines.ORB().describe(_rgb(path), k)[0], True),
    }
    pairs = hpatches.list_hpatches(root)
    t = np.arange(1, 11)
    for name, (describe, binary) in describers.items():
        ref = [_reference(p, describe, binary) for p in pairs]
        got = r["methods"][name]
        for group, chosen in (("illumination", [0, 1]), ("viewpoint", [2, 3]), ("overall", [0, 1, 2, 3])):
            mma = np.mean([100 * (ref[k][0][:, None] <= t).mean(0) if len(ref[k][0]) else np.zeros(10)
                           for k in chosen], axis=0)
            np.testing.assert_allclose(got[group]["mma"], mma, atol=1e-9, err_msg=f"{name} {group}")
            corners = np.array([ref[k][1] for k in chosen])
            acc = [100 * np.mean(corners <= u) for u in (1, 3, 5)]
            np.testing.assert_allclose(got[group]["homography_accuracy"], acc, err_msg=f"{name} {group}")
            assert got[group]["mean_matches"] == pytest.approx(np.mean([len(ref[k][0]) for k in chosen]))
        for row, (_, corner) in zip(r["pairs"][name], ref):
            if math.isfinite(corner):
                assert row["corner_error"] == pytest.approx(corner, rel=1e-6, abs=1e-9)
            else:
                assert row["corner_error"] == "inf"
        # The known answer: image 2 of i_synth is image 1, every keypoint matches itself.
        same = r["pairs"][name][0]
        assert same["pair"] == "i_synth/1-2" and same["mma"] == [100.0] * 10 and same["corner_error"] < 1e-6
    # The pairs list holds the viewpoint pairs: the same numbers.
    listed = result["sources"][next(s for s in result["sources"] if s.startswith("pairs:"))]
    assert list(listed["groups"]) == ["overall"]
    for name in describers:
        assert listed["methods"][name]["overall"] == r["methods"][name]["viewpoint"]
    assert set(r["methods"]) == {"pretrained 32D-GL", "ORB", "SIFT", "RootSIFT", "patches"}
    image = cv2.imread(str(out / "mma.png"))
    assert image is not None and image.shape[0] > 100
    md = (out / "matching.md").read_text()
    assert "viewpoint: 2 pairs of 1 sequence(s)" in md and "| RootSIFT |" in md


def test_bad_sources_exit_2_before_anything_is_written(root, tmp_path, capsys):
    out = tmp_path / "out"
    bad_seq = tmp_path / "bad" / "v_x"
    bad_seq.mkdir(parents=True)
    _write(bad_seq / "1.png", _texture(2, (24, 32)))
    _write(bad_seq / "2.png", _texture(2, (24, 32)))
    (bad_seq / "H_1_2").write_text("1 2 3\n")
    for argv, message in [
        (["--source", f"hpatches:{tmp_path / 'missing'}"], "not a folder"),
        (["--source", f"hpatches:{tmp_path / 'bad'}"], "H_1_2"),
        (["--source", f"pairs:{tmp_path / 'nolist.txt'}"], "nolist.txt"),
        (["--source", f"hpatches:dir={root}"], "unknown option"),
        (["--sweep", "spin"], "--sweep"),
        (["--sift-sizes", "3,x"], "--sift-sizes"),
        (["--sift-sizes", "3,-1"], "--sift-sizes"),
    ]:
        rc = matching_script.main(["pretrained:32D-GL", "--no-middlebury", "--no-homography", *argv, "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.count("\n") == 0 and message in err and "error:" in err, (argv, err)
        assert not out.exists()
