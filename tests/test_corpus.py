"""sand_jax.data.corpus: the photo corpus built from Debian packages.

Builds from tiny .deb files made here with ``dpkg-deb --build`` (no network): a fake package
with two "photos" at manifest paths, a test manifest passed to ``build_corpus(manifest=...)``.
Resized copies are checked against ``cv2.resize`` run here on the original files, at sizes
computed by hand.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import stat
import subprocess

import cv2
import numpy as np
import pytest

from sand_jax.data import corpus
from sand_jax.data.record import DataError

pytestmark = pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")

PKG, VER = "fake-photos", "1:1.0-1"  # an epoch, as plasma-workspace-wallpapers has
JPG = "usr/share/backgrounds/fake/Meadow.jpg"  # 300x200: resized
PNG = "usr/share/wallpapers/Quiet/contents/images/90x60.png"  # 90x60: smaller than max side
MAX_SIDE = 128


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """A folder of one fake .deb, its test manifest, and the original image files."""
    root = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    tree = root / "tree"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN" / "control").write_text(
        f"Package: {PKG}\nVersion: {VER}\nArchitecture: all\nMaintainer: t <t@example.org>\n"
        "Description: test photos\n"
    )
    jpg = (rng.random((200, 300, 3)) * 255).astype(np.uint8)
    png = (rng.random((60, 90, 3)) * 255).astype(np.uint8)
    for rel, image in ((JPG, jpg), (PNG, png)):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(tree / rel), image)
    debs = root / "debs"
    debs.mkdir()
    deb = debs / "fake-photos_1%3a1.0-1_all.deb"
    subprocess.run(["dpkg-deb", "--root-owner-group", "-Zgzip", "--build", str(tree), str(deb)],
                   check=True, capture_output=True)

    def entry(name, rel, split, w, h):
        digest = hashlib.sha256((tree / rel).read_bytes()).hexdigest()
        return {"name": name, "package": PKG, "version": VER, "path": rel, "sha256": digest,
                "size": [w, h], "licence": "GPL-2+", "copyright": "2024 test", "split": split}

    photos = [entry("fake-photos-meadow", JPG, "train", 300, 200),
              entry("fake-photos-quiet", PNG, "validation", 90, 60)]
    manifest = root / "manifest.json"
    manifest.write_text(json.dumps({"format": 1, "photos": photos}))
    return {"root": root, "debs": debs, "deb": deb, "manifest": manifest, "photos": photos, "tree": tree}


def _quiet(*_):
    pass


def _manifest_with(fake, tmp_path, **changes):
    """The test manifest with ``changes`` to its first photo (a version change to both: one
    package has one version)."""
    photos = [dict(fake["photos"][0], **changes), dict(fake["photos"][1])]
    if "version" in changes:
        photos[1]["version"] = changes["version"]
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"format": 1, "photos": photos}))
    return path


@pytest.fixture(scope="module")
def built(fake, tmp_path_factory):
    out = tmp_path_factory.mktemp("built") / "corpus"
    corpus.build_corpus(out, max_side=MAX_SIDE, debs_dir=fake["debs"], manifest=fake["manifest"], log=_quiet)
    return out


def test_resized_copies_match_cv2_resize(fake, built):
    original = cv2.imread(str(fake["tree"] / JPG), cv2.IMREAD_COLOR)
    # 300x200 to a longest side of 128: 128 x round(200 * 128 / 300) = 128 x 85
    expected = cv2.resize(original, (128, 85), interpolation=cv2.INTER_AREA)
    stored = cv2.imread(str(built / "train" / "fake-photos-meadow.png"), cv2.IMREAD_COLOR)
    assert stored.shape == (85, 128, 3)
    np.testing.assert_array_equal(stored, expected)
    # 90x60 already fits: kept as it is (never upscaled), PNG is lossless
    small = cv2.imread(str(built / "validation" / "fake-photos-quiet.png"), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(small, cv2.imread(str(fake["tree"] / PNG), cv2.IMREAD_COLOR))


def test_built_manifest_and_corpus_photos(fake, built):
    m = json.loads((built / "manifest.json").read_text())
    assert m["max_side"] == MAX_SIDE
    assert [p["file"] for p in m["photos"]] == ["train/fake-photos-meadow.png",
                                                "validation/fake-photos-quiet.png"]
    assert [p["sha256"] for p in m["photos"]] == [p["sha256"] for p in fake["photos"]]
    assert corpus.corpus_photos(built, "train") == [built / "train" / "fake-photos-meadow.png"]
    assert corpus.validation_photos(built) == [built / "validation" / "fake-photos-quiet.png"]
    assert not list(built.rglob("*.partial"))
    with pytest.raises(DataError, match="split must be one of"):
        corpus.corpus_photos(built, "test")


def test_corpus_photos_refuses_a_folder_that_is_not_a_corpus(tmp_path):
    (tmp_path / "train").mkdir()
    with pytest.raises(DataError, match=r"is not a built photo corpus") as e:
        corpus.corpus_photos(tmp_path, "train")
    assert "\n" not in str(e.value)


def test_second_build_is_a_no_op_and_force_rebuilds(fake, built):
    files = sorted(built.rglob("*"))
    before = {f: f.stat().st_mtime_ns for f in files}
    lines = []
    corpus.build_corpus(built, max_side=MAX_SIDE, debs_dir=fake["debs"], manifest=fake["manifest"],
                        log=lines.append)
    assert len(lines) == 1 and "nothing to do" in lines[0]
    assert {f: f.stat().st_mtime_ns for f in sorted(built.rglob("*"))} == before
    # other settings into a built corpus: refused without --force, nothing touched
    with pytest.raises(DataError, match="--force rebuilds it"):
        corpus.build_corpus(built, max_side=64, debs_dir=fake["debs"], manifest=fake["manifest"], log=_quiet)
    assert {f: f.stat().st_mtime_ns for f in sorted(built.rglob("*"))} == before
    # --force at the same settings rewrites every file, with the same content
    contents = {f: f.read_bytes() for f in files if f.is_file()}
    corpus.build_corpus(built, max_side=MAX_SIDE, debs_dir=fake["debs"], manifest=fake["manifest"],
                        force=True, log=_quiet)
    assert all(f.stat().st_mtime_ns != before[f] for f in contents)
    assert {f: f.read_bytes() for f in contents} == contents


def test_sha_mismatch_names_the_file_and_writes_nothing(fake, tmp_path):
    bad = _manifest_with(fake, tmp_path, sha256="0" * 64)
    out = tmp_path / "out"
    with pytest.raises(DataError) as e:
        corpus.build_corpus(out, max_side=MAX_SIDE, debs_dir=fake["debs"], manifest=bad, log=_quiet)
    msg = str(e.value)
    found = hashlib.sha256((fake["tree"] / JPG).read_bytes()).hexdigest()
    assert "\n" not in msg and PKG in msg and JPG in msg and "0" * 64 in msg and found in msg
    assert not out.exists()


def test_missing_version_in_debs_is_refused(fake, tmp_path):
    other = _manifest_with(fake, tmp_path, version="2.0-1")
    with pytest.raises(DataError, match=re.escape(f"no .deb of {PKG}=2.0-1 in")):
        corpus.build_corpus(tmp_path / "out", debs_dir=fake["debs"], manifest=other, log=_quiet)
    assert not (tmp_path / "out").exists()


def _bin_with(tmp_path, apt_get_script: str | None):
    """A PATH folder holding dpkg-deb (and the tar it runs) and, if given, a fake apt-get (a
    shell script)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("dpkg-deb", "tar"):
        (bin_dir / tool).symlink_to(shutil.which(tool))
    if apt_get_script is not None:
        apt = bin_dir / "apt-get"
        apt.write_text("#!/bin/sh\n" + apt_get_script)
        apt.chmod(apt.stat().st_mode | stat.S_IXUSR)
    return bin_dir


def test_apt_get_missing_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(_bin_with(tmp_path, None)))
    out = tmp_path / "corpus"
    assert corpus.main(["build", str(out)]) == 2  # the shipped manifest
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("python -m sand_jax.data.corpus: error: apt-get not found: the corpus is built "
                          "from Debian packages;")
    assert not out.exists()


def test_download_through_apt_get(fake, tmp_path, monkeypatch):
    # apt-get download NAME=VERSION writes the .deb into the working folder: a stand-in that
    # answers only the manifest's NAME=VERSION
    script = f'[ "$1" = download ] && [ "$2" = "{PKG}={VER}" ] && ' \
             f'{shutil.which("cp")} "{fake["deb"]}" . && exit 0\n' \
             'echo "E: Version not found" >&2; exit 100\n'
    monkeypatch.setenv("PATH", str(_bin_with(tmp_path, script)))
    out = tmp_path / "corpus"
    corpus.build_corpus(out, max_side=MAX_SIDE, manifest=fake["manifest"], log=_quiet)
    assert corpus.corpus_photos(out, "train") == [out / "train" / "fake-photos-meadow.png"]
    other = _manifest_with(fake, tmp_path, version="2.0-1")
    with pytest.raises(DataError, match=re.escape(f"cannot download {PKG}=2.0-1 with apt-get download: "
                                                  "E: Version not found")):
        corpus.build_corpus(tmp_path / "out2", manifest=other, log=_quiet)
    assert not (tmp_path / "out2").exists()


def test_dir_that_is_a_file_or_holds_other_files_is_refused(fake, tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("mine")
    assert corpus.main(["build", str(target), "--debs", str(fake["debs"])]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{target} is a file" in err
    assert target.read_text() == "mine"
    (tmp_path / "d" / "train").mkdir(parents=True)
    (tmp_path / "d" / "train" / "holiday.png").write_bytes(b"mine")
    with pytest.raises(DataError, match="holiday.png is not in the corpus manifest"):
        corpus.build_corpus(tmp_path / "d", debs_dir=fake["debs"], manifest=fake["manifest"], log=_quiet)
    assert (tmp_path / "d" / "train" / "holiday.png").read_bytes() == b"mine"
    with pytest.raises(DataError, match="--max-side must be a positive integer"):
        corpus.build_corpus(tmp_path / "e", max_side=0, debs_dir=fake["debs"], manifest=fake["manifest"])


def test_load_manifest_refuses_an_entry_without_a_field(fake, tmp_path):
    photos = [{k: v for k, v in fake["photos"][0].items() if k != "licence"}]
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"format": 1, "photos": photos}))
    with pytest.raises(DataError, match=r"photos\[0\] lacks licence"):
        corpus.load_manifest(path)


def test_photo_name():
    assert corpus.photo_name("mate-backgrounds", "usr/share/backgrounds/mate/nature/LadyBird.jpg") == \
        "mate-backgrounds-ladybird"
    assert corpus.photo_name("plasma-workspace-wallpapers",
                             "usr/share/wallpapers/summer_1am/contents/images/2560x1600.jpg") == \
        "plasma-workspace-wallpapers-summer-1am"


def test_shipped_manifest_is_well_formed():
    # read as plain JSON here, not through load_manifest's own checks
    m = json.loads(corpus.MANIFEST_PATH.read_text())
    photos = m["photos"]
    fields = {"name", "package", "version", "path", "sha256", "size", "licence", "copyright", "split"}
    for p in photos:
        assert fields <= set(p), p.get("name")
        assert re.fullmatch(r"[0-9a-f]{64}", p["sha256"]), p["name"]
        assert len(p["size"]) == 2 and min(p["size"]) > 0, p["name"]
        assert p["name"] == corpus.photo_name(p["package"], p["path"])
        assert p["split"] in ("train", "validation")
        assert m["reviewed_packages"][p["package"]]["version"] == p["version"]
    names = [p["name"] for p in photos]
    assert len(set(names)) == len(names)
    assert len({p["sha256"] for p in photos}) == len(photos)  # no picture twice
    validation = [p for p in photos if p["split"] == "validation"]
    train = [p for p in photos if p["split"] == "train"]
    assert train and validation
    assert 0.15 <= len(validation) / len(photos) <= 0.3
    # every package that gives photos gives validation photos too
    assert {p["package"] for p in validation} == {p["package"] for p in photos}
    for package, info in m["reviewed_packages"].items():
        assert info["photos"] == sum(p["package"] == package for p in photos), package
    assert corpus.VALIDATION_NAMES == tuple(sorted(p["name"] for p in validation))
    corpus.load_manifest()  # and the module's own checks accept it


def test_size_mismatch_is_refused_before_anything_is_written(fake, tmp_path):
    bad = _manifest_with(fake, tmp_path, size=[301, 200])
    out = tmp_path / "out"
    message = f"{JPG} of {PKG} {VER} is 300x200, the manifest says 301x200"
    with pytest.raises(DataError, match=re.escape(message)):
        corpus.build_corpus(out, max_side=MAX_SIDE, debs_dir=fake["debs"], manifest=bad, log=_quiet)
    assert not out.exists()
