"""A photo corpus anyone can rebuild offline: the photographs of Debian's wallpaper packages.

The shipped manifest (``corpus_manifest.json`` beside this module) lists, for each photograph,
the Debian package and version it comes from, its path inside the package, the SHA-256 of the
original file, its size, its licence (from the package's ``usr/share/doc/<pkg>/copyright``) and
its split (``train`` or ``validation``, fixed by file). Only natural photographs are listed:
renders, illustrations, gradients, logos and dark variants of a picture were left out by hand.

::

    python -m sand_jax.data.corpus build DIR [--max-side 1024] [--debs DEBS] [--force]

downloads each package with ``apt-get download NAME=VERSION`` into a temporary folder (or takes
the ``.deb`` from ``--debs``), unpacks it with ``dpkg-deb -x`` (nothing is installed), checks
every listed file's SHA-256, and writes ``DIR/train/<name>.png``, ``DIR/validation/<name>.png``
(longest side at most ``--max-side``, ``cv2.INTER_AREA``, never upscaled) and last
``DIR/manifest.json`` (the entries used and the max side), each file atomically. A second build
into a complete DIR does nothing and says so; ``--force`` rebuilds. Bad input (no apt-get or
dpkg-deb, a version that cannot be downloaded, DIR a file, a digest mismatch) is one line on
stderr and exit status 2, before anything is written into DIR.

Python: :func:`build_corpus`, :func:`corpus_photos` (the PNGs of one split of a built corpus),
:func:`validation_photos` and :data:`VALIDATION_NAMES` (the corpus's validation photographs,
for validation homography pairs), :func:`load_manifest`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from sand_jax.atomic import write_bytes_atomic, write_text_atomic
from sand_jax.data.record import DataError

__all__ = [
    "DEFAULT_MAX_SIDE", "MANIFEST_PATH", "SPLITS", "VALIDATION_NAMES", "build_corpus",
    "corpus_photos", "load_manifest", "main", "photo_name", "resized_size", "validation_photos",
]

PROG = "python -m sand_jax.data.corpus"
MANIFEST_PATH = Path(__file__).with_name("corpus_manifest.json")
BUILT_MANIFEST = "manifest.json"  # written last into a built corpus: its presence means complete
SPLITS: tuple[str, ...] = ("train", "validation")
DEFAULT_MAX_SIDE = 1024
MANIFEST_FORMAT = 1
_ENTRY_FIELDS: tuple[str, ...] = (
    "name", "package", "version", "path", "sha256", "size", "licence", "copyright", "split",
)
_NAME_RE = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")
_SHA_RE = re.compile(r"[0-9a-f]{64}")


def photo_name(package: str, path: str) -> str:
    """The stable, readable name of a photo: ``package`` and the picture's name as a lowercase
    slug. The picture's name is the file stem, except in KDE's layout
    (``wallpapers/<Name>/contents/images/<W>x<H>.jpg``), where the stem is a resolution and the
    picture is named by its folder."""
    parts = Path(path).parts
    picture = Path(path).stem
    if len(parts) >= 4 and parts[-2] == "images" and parts[-3] == "contents":
        picture = parts[-4]
    return re.sub(r"[^a-z0-9]+", "-", f"{package}-{picture}".lower()).strip("-")


def _check_manifest(manifest: Any, source: str) -> dict[str, Any]:
    """``manifest`` if it is a well-formed corpus manifest, else a one-line DataError."""
    if not isinstance(manifest, dict) or not isinstance(manifest.get("photos"), list):
        raise DataError(f"{source}: not a corpus manifest (no 'photos' list)")
    if manifest.get("format") != MANIFEST_FORMAT:
        raise DataError(f"{source}: manifest format {manifest.get('format')!r}, expected {MANIFEST_FORMAT}")
    names: set[str] = set()
    versions: dict[str, str] = {}
    for i, e in enumerate(manifest["photos"]):
        where = f"{source}: photos[{i}]"
        if not isinstance(e, dict):
            raise DataError(f"{where} is not an object")
        missing = [f for f in _ENTRY_FIELDS if f not in e]
        if missing:
            raise DataError(f"{where} lacks {', '.join(missing)}")
        if not (isinstance(e["name"], str) and _NAME_RE.fullmatch(e["name"])):
            raise DataError(f"{where}: name {e['name']!r} is not a lowercase slug")
        if e["name"] in names:
            raise DataError(f"{where}: name {e['name']!r} is listed twice")
        names.add(e["name"])
        if not (isinstance(e["sha256"], str) and _SHA_RE.fullmatch(e["sha256"])):
            raise DataError(f"{where} ({e['name']}): sha256 must be 64 lowercase hex digits")
        size = e["size"]
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise DataError(f"{where} ({e['name']}): size must be [width, height], got {size!r}")
        if e["split"] not in SPLITS:
            raise DataError(f"{where} ({e['name']}): split {e['split']!r} is not one of {', '.join(SPLITS)}")
        for f in ("package", "version", "path", "licence", "copyright"):
            if not (isinstance(e[f], str) and e[f]):
                raise DataError(f"{where} ({e['name']}): {f} must be a non-empty string")
        if versions.setdefault(e["package"], e["version"]) != e["version"]:
            raise DataError(f"{where} ({e['name']}): {e['package']} {e['version']}, but another photo "
                            f"names {e['package']} {versions[e['package']]}: one version a package")
        if Path(e["path"]).is_absolute() or ".." in Path(e["path"]).parts:
            raise DataError(f"{where} ({e['name']}): path {e['path']!r} must be relative, inside the package")
    return manifest


def load_manifest(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """The corpus manifest at ``path`` (default: the shipped one), checked: every photo entry
    has all of ``name, package, version, path, sha256, size, licence, copyright, split``, unique
    names, 64-hex digests, ``size = [width, height]`` and a split in :data:`SPLITS`."""
    path = Path(MANIFEST_PATH if path is None else path)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read corpus manifest {path}: {e}") from None
    return _check_manifest(manifest, str(path))


def _shipped_validation_names() -> tuple[str, ...]:
    return tuple(sorted(p["name"] for p in load_manifest()["photos"] if p["split"] == "validation"))


# The names of the corpus's validation photographs (``DIR/validation/<name>.png``): the trainer
# builds its validation homography pairs of photos from these, never trains on them.
VALIDATION_NAMES: tuple[str, ...] = _shipped_validation_names()


def resized_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """``(width, height)`` scaled so that the longest side is at most ``max_side`` (rounded,
    aspect ratio kept, at least 1 px); unchanged when it already fits (never upscaled)."""
    longest = max(width, height)
    if longest <= max_side:
        return width, height
    scale = max_side / longest
    return max(1, round(width * scale)), max(1, round(height * scale))


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _run(cmd: Sequence[str], cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True, check=False)


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "no message"


def _deb_identity(deb: Path) -> tuple[str, str] | None:
    """``(Package, Version)`` of a ``.deb`` (``dpkg-deb -f``), or None if it is not one."""
    out = _run(["dpkg-deb", "-f", str(deb), "Package", "Version"])
    if out.returncode != 0:
        return None
    fields = dict(line.split(": ", 1) for line in out.stdout.splitlines() if ": " in line)
    if "Package" not in fields or "Version" not in fields:
        return None
    return fields["Package"].strip(), fields["Version"].strip()


def _find_deb(debs_dir: Path, package: str, version: str) -> Path:
    """The ``.deb`` of ``package=version`` in ``debs_dir`` (checked with ``dpkg-deb -f``)."""
    for deb in sorted(debs_dir.glob(f"{package}_*.deb")):
        if _deb_identity(deb) == (package, version):
            return deb
    raise DataError(f"no .deb of {package}={version} in {debs_dir} (--debs)")


def _download_deb(package: str, version: str, into: Path) -> Path:
    """``apt-get download package=version`` into ``into``; the downloaded file."""
    before = set(into.glob("*.deb"))
    out = _run(["apt-get", "download", f"{package}={version}"], cwd=into)
    new = sorted(set(into.glob("*.deb")) - before)
    if out.returncode != 0 or len(new) != 1:
        raise DataError(
            f"cannot download {package}={version} with apt-get download: "
            f"{_last_line(out.stderr + out.stdout)}"
        )
    return new[0]


def _check_tools(need_apt: bool) -> None:
    if need_apt and shutil.which("apt-get") is None:
        raise DataError(
            "apt-get not found: the corpus is built from Debian packages; run on Debian/Ubuntu, "
            "or pass --debs DIR with the .deb files downloaded elsewhere"
        )
    if shutil.which("dpkg-deb") is None:
        raise DataError("dpkg-deb not found: the corpus is unpacked from Debian packages with "
                        "dpkg-deb (package dpkg)")


def _built_manifest(photos: list[dict[str, Any]], max_side: int) -> dict[str, Any]:
    return {"format": MANIFEST_FORMAT, "max_side": max_side,
            "photos": [dict(p, file=f"{p['split']}/{p['name']}.png") for p in photos]}


def _read_built(out_dir: Path) -> dict[str, Any] | None:
    """The ``manifest.json`` of a built corpus in ``out_dir``, or None where there is none."""
    path = out_dir / BUILT_MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _is_complete(out_dir: Path, wanted: dict[str, Any]) -> bool:
    built = _read_built(out_dir)
    return built == wanted and all((out_dir / p["file"]).is_file() for p in wanted["photos"])


def _check_out_dir(out_dir: Path, wanted: dict[str, Any], force: bool) -> list[Path]:
    """Refuses a DIR that is a file or holds what a build would overwrite and did not write;
    returns the stale corpus PNGs that a ``--force`` rebuild removes."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"{out_dir} is a file, not a folder: choose a folder for the corpus")
    if not out_dir.exists():
        return []
    others = sorted(p.name for p in out_dir.iterdir() if p.name not in (*SPLITS, BUILT_MANIFEST))
    if others:
        raise DataError(f"{out_dir} holds {others[0]}, which is not part of a photo corpus: "
                        "choose an empty or new folder")
    built = _read_built(out_dir)
    expected = {p["file"] for p in wanted["photos"]}
    stale: list[Path] = []
    for split in SPLITS:
        folder = out_dir / split
        if folder.exists() and not folder.is_dir():
            raise DataError(f"{folder} is a file, not a folder of the corpus")
        if folder.is_dir():
            for f in sorted(folder.iterdir()):
                if f"{split}/{f.name}" in expected:
                    continue
                # A file the manifest does not name: only a rebuild (--force) of a built corpus
                # (its manifest.json says this folder is ours) may remove corpus PNGs.
                if not (force and built is not None and f.suffix == ".png" and f.is_file()):
                    raise DataError(f"{f} is not in the corpus manifest: choose an empty or new folder "
                                    "(or --force, which rebuilds a built corpus)")
                stale.append(f)
    if built is not None and built != wanted and not force:
        raise DataError(f"{out_dir} holds a corpus built with other settings or another manifest: "
                        "--force rebuilds it")
    return stale


def _fetch_and_extract(photos: list[dict[str, Any]], debs_dir: Path | None, work: Path) -> dict[str, Path]:
    """Unpacks each package the photos come from into ``work/x/<package>``; returns the
    unpacked roots by package."""
    roots: dict[str, Path] = {}
    downloads = work / "debs"
    downloads.mkdir()
    for package, version in sorted({(p["package"], p["version"]) for p in photos}):
        if debs_dir is not None:
            deb = _find_deb(debs_dir, package, version)
        else:
            deb = _download_deb(package, version, downloads)
        root = work / "x" / package
        root.mkdir(parents=True)
        out = _run(["dpkg-deb", "-x", str(deb), str(root)])
        if out.returncode != 0:
            raise DataError(f"dpkg-deb -x {deb.name} failed: {_last_line(out.stderr)}")
        roots[package] = root
    return roots


def _verified_sources(photos: list[dict[str, Any]], roots: dict[str, Path]) -> list[Path]:
    """The unpacked file of every photo, each checked against its manifest digest."""
    sources = []
    for p in photos:
        src = roots[p["package"]] / p["path"]
        if not src.is_file():
            raise DataError(f"{p['package']} {p['version']} has no file {p['path']}")
        found = _sha256(src)
        if found != p["sha256"]:
            raise DataError(f"SHA-256 mismatch in {p['package']} {p['version']}: {p['path']}: "
                            f"expected {p['sha256']}, found {found}")
        sources.append(src)
    return sources


def _resized_png(src: Path, entry: dict[str, Any], max_side: int) -> bytes:
    """The PNG bytes of ``src`` resized to :func:`resized_size`, after checking its size
    against the manifest's."""
    import cv2  # where it is used: the manifest helpers and corpus_photos need no OpenCV

    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"cannot decode {entry['path']} of {entry['package']} {entry['version']}")
    h, w = image.shape[:2]
    if [w, h] != entry["size"]:
        raise DataError(f"{entry['path']} of {entry['package']} {entry['version']} is {w}x{h}, "
                        f"the manifest says {entry['size'][0]}x{entry['size'][1]}")
    size = resized_size(w, h, max_side)
    if size != (w, h):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise DataError(f"cannot encode {entry['name']} as PNG")
    return png.tobytes()


def build_corpus(
    out_dir: str | os.PathLike,
    *,
    max_side: int = DEFAULT_MAX_SIDE,
    debs_dir: str | os.PathLike | None = None,
    force: bool = False,
    manifest: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """Builds the photo corpus into ``out_dir`` (module docstring) and returns it.

    Args:
      out_dir: the corpus folder: ``train/<name>.png``, ``validation/<name>.png`` and
        ``manifest.json`` (the manifest's entries with their ``file``, and ``max_side``).
      max_side: longest side of the stored copies in px (>= 1); smaller photos are kept as
        they are (never upscaled), larger ones resized with ``cv2.INTER_AREA``.
      debs_dir: a folder of already downloaded ``.deb`` files to use instead of
        ``apt-get download`` (each identified by its Package and Version fields).
      force: rebuild even where ``out_dir`` holds a complete corpus (or one built with other
        settings; its PNGs that the manifest no longer names are removed).
      manifest: the corpus manifest (default: the shipped :data:`MANIFEST_PATH`).
      log: where progress lines go (``print``; pass ``lambda *_: None`` to silence).

    Raises:
      DataError: one line, before anything is written into ``out_dir``: apt-get or dpkg-deb
        missing, a package version that cannot be had, ``out_dir`` a file or holding other
        files, a file whose SHA-256 or size differs from the manifest.
    """
    if isinstance(max_side, bool) or not isinstance(max_side, int) or max_side < 1:
        raise DataError(f"--max-side must be a positive integer, got {max_side!r}")
    out_dir = Path(out_dir)
    photos = load_manifest(manifest)["photos"]
    if not photos:
        raise DataError("the corpus manifest lists no photos")
    wanted = _built_manifest(photos, max_side)
    stale = _check_out_dir(out_dir, wanted, force)
    if not force and _is_complete(out_dir, wanted):
        log(f"{out_dir}: the corpus is complete ({len(photos)} photos, max side {max_side}); "
            "nothing to do (--force rebuilds)")
        return out_dir
    if debs_dir is not None:
        debs_dir = Path(debs_dir)
        if not debs_dir.is_dir():
            raise DataError(f"--debs {debs_dir} is not a folder")
    _check_tools(need_apt=debs_dir is None)
    with tempfile.TemporaryDirectory(prefix="sand-corpus-") as tmp:
        roots = _fetch_and_extract(photos, debs_dir, Path(tmp))
        sources = _verified_sources(photos, roots)
        # Held in memory (the stored copies, 19 MB at the default max side) so that a file
        # that does not decode or has another size is refused before anything is written.
        pngs = [_resized_png(src, entry, max_side) for src, entry in zip(sources, wanted["photos"])]
        # Everything is checked: only now is anything written into out_dir.
        for split in SPLITS:
            (out_dir / split).mkdir(parents=True, exist_ok=True)
        # The manifest goes first out and last in: a corpus without it is incomplete.
        (out_dir / BUILT_MANIFEST).unlink(missing_ok=True)
        for f in stale:
            f.unlink()
        for png, entry in zip(pngs, wanted["photos"]):
            write_bytes_atomic(out_dir / entry["file"], png)
        write_text_atomic(out_dir / BUILT_MANIFEST, json.dumps(wanted, indent=1, ensure_ascii=False) + "\n")
    counts = {s: sum(p["split"] == s for p in photos) for s in SPLITS}
    log(f"{out_dir}: wrote {len(photos)} photos (train {counts['train']}, validation "
        f"{counts['validation']}), longest side <= {max_side} px")
    return out_dir


def corpus_photos(corpus_dir: str | os.PathLike, split: str) -> list[Path]:
    """The PNGs of ``split`` (``'train'`` or ``'validation'``) of the corpus built in
    ``corpus_dir``, sorted; a one-line DataError if it is not a built corpus or a file is
    missing."""
    if split not in SPLITS:
        raise DataError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    corpus_dir = Path(corpus_dir)
    built = _read_built(corpus_dir)
    if not isinstance(built, dict) or not isinstance(built.get("photos"), list):
        raise DataError(f"{corpus_dir} is not a built photo corpus (no readable {BUILT_MANIFEST}): "
                        f"build it with {PROG} build {corpus_dir}")
    out = []
    for p in built["photos"]:
        if not isinstance(p, dict) or "file" not in p or "split" not in p:
            raise DataError(f"{corpus_dir / BUILT_MANIFEST}: a photo entry lacks file or split")
        if p["split"] == split:
            path = corpus_dir / p["file"]
            if not path.is_file():
                raise DataError(f"{path} is missing from the corpus: rebuild with "
                                f"{PROG} build {corpus_dir} --force")
            out.append(path)
    return sorted(out)


def validation_photos(corpus_dir: str | os.PathLike) -> list[Path]:
    """The corpus's validation photographs (``corpus_dir/validation/*.png`` of the build),
    sorted: the photos of the trainer's validation homography pairs."""
    return corpus_photos(corpus_dir, "validation")


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse prints the usage too: one line only
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog=PROG, description="The photo corpus built from Debian's wallpaper packages.")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="download, check and resize the corpus into DIR")
    b.add_argument("dir", metavar="DIR", help="the corpus folder (train/, validation/, manifest.json)")
    b.add_argument("--max-side", type=int, default=DEFAULT_MAX_SIDE,
                   help=f"longest side of the stored PNGs in px (default {DEFAULT_MAX_SIDE}; never upscaled)")
    b.add_argument("--debs", metavar="DEBS", default=None,
                   help="a folder of already downloaded .deb files, used instead of apt-get download")
    b.add_argument("--force", action="store_true", help="rebuild even where DIR holds a complete corpus")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``build`` (module docstring); returns the exit status."""
    args = build_parser().parse_args(argv)  # subparsers inherit the one-line error
    try:
        build_corpus(args.dir, max_side=args.max_side, debs_dir=args.debs, force=args.force)
    except DataError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
