"""The disk cache of rendered records (sand_jax.data.disk_cache, train.main --data-cache)."""

import numpy as np
import pytest

from sand_jax.data import disk_cache
from sand_jax.data.sources import build_source
from train import config as config_lib
from train.data import build_training_source

OPTIONS = dict(crop_hw=(32, 48), n_positives=16, min_positives=0)


def same(a, b):
    for x, y in zip(a[:4], b[:4]):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)
    assert a.num_available == b.num_available


def test_cached_records_equal_fresh_ones_bit_for_bit(tmp_path):
    fresh = build_source("photos", **OPTIONS)
    key = disk_cache.cache_key("photos", OPTIONS)
    cached = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
    first = cached.get(3, 5)  # rendered and written
    again = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key).get(3, 5)  # read back
    same(first, fresh.get(3, 5))
    same(again, fresh.get(3, 5))
    assert (tmp_path / key / "3" / "5.npz").is_file()
    assert not list((tmp_path / key / "3").glob("*.tmp"))


def test_damaged_file_is_rendered_again(tmp_path):
    key = disk_cache.cache_key("photos", OPTIONS)
    cached = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
    cached.get(0, 1)
    (tmp_path / key / "0" / "1.npz").write_bytes(b"not a zip")
    again = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
    with pytest.warns(disk_cache.CacheWarning, match="1.npz: damaged cache entry .*BadZipFile"):
        same(again.get(0, 1), build_source("photos", **OPTIONS).get(0, 1))
    assert again.misses == 1 and again.hits == 0


def test_key_depends_on_options_and_code(monkeypatch):
    a = disk_cache.cache_key("photos", OPTIONS)
    assert disk_cache.cache_key("photos", {**OPTIONS, "n_positives": 17}) != a
    assert disk_cache.cache_key("scenes", OPTIONS) != a
    monkeypatch.setattr(disk_cache, "_code_digest", lambda: "another renderer")
    assert disk_cache.cache_key("photos", OPTIONS) != a


def test_flag_is_not_part_of_the_config(tmp_path):
    config, _, options = config_lib.parse_command(["--data", "photos", "--data-cache", str(tmp_path)])
    assert options["data_cache"] == str(tmp_path)
    assert config == config_lib.parse_args(["--data", "photos"])[0]  # a run resumes with or without it
    source = build_training_source(config, cache=options["data_cache"])
    assert isinstance(source, disk_cache.CachedSource)
    blocked = tmp_path / "file"
    blocked.write_text("x")
    with pytest.raises(config_lib.ConfigError, match="data-cache"):
        config_lib.parse_command(["--data-cache", str(blocked)])


def _central_entry(blob: bytes, name: bytes) -> int:
    """The offset of ``name``'s central-directory record in a zip file's bytes."""
    at = blob.index(b"PK\x01\x02")
    while blob[at + 46:at + 46 + int.from_bytes(blob[at + 28:at + 30], "little")] != name:
        at = blob.index(b"PK\x01\x02", at + 4)
    return at


def _damaged_entries(good: bytes) -> dict[str, bytes]:
    """D1 and D2: one valid entry's bytes with a few of them changed."""
    out = {}
    unknown = bytearray(good)  # two bytes of image1's compression method, local and central (D1)
    at = _central_entry(good, b"image1.npy")
    unknown[8:10] = unknown[at + 10:at + 12] = (99).to_bytes(2, "little")
    out["unknown compression method"] = bytes(unknown)
    lzma = bytearray(good)
    lzma[8:10] = lzma[at + 10:at + 12] = (14).to_bytes(2, "little")  # LZMA over stored bytes
    out["lzma"] = bytes(lzma)
    out["float16 header"] = good.replace(b"'descr': '<f4'", b"'descr': '<f2'", 1)  # D2: numpy reads half
    out["shape digit"] = good.replace(b"(32, 48, 3)", b"(16, 48, 3)", 1)  # D2: numpy stops early
    return out


def test_damaged_entries_are_rendered_again_with_a_warning(tmp_path):
    """D1, D2: entries whose compression field, dtype or shape bytes changed are refused (the
    whole member is read, so its CRC-32 is checked), named in a CacheWarning and replaced by
    the record rendered again, equal to a fresh one; the next run reads the repaired entry."""
    key = disk_cache.cache_key("photos", OPTIONS)
    fresh = build_source("photos", **OPTIONS).get(0, 1)
    disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key).get(0, 1)
    path = tmp_path / key / "0" / "1.npz"
    good = path.read_bytes()
    for what, blob in _damaged_entries(good).items():
        assert blob != good, what
        path.write_bytes(blob)
        cached = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
        with pytest.warns(disk_cache.CacheWarning, match=f"{path.name}: damaged cache entry"):
            same(cached.get(0, 1), fresh)
        assert cached.misses == 1, what
        again = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
        same(again.get(0, 1), fresh)
        assert again.hits == 1, what  # replaced: read back without a warning


@pytest.mark.parametrize("change", ["other crop", "other positives", "nan image", "image above 1", "nan match"])
def test_valid_files_of_another_record_are_refused_on_read(change, tmp_path):
    """D2: a well-formed .npz of the wrong shape, or holding NaN or out-of-range images or a
    NaN valid match, is not the source's record: read_entry refuses it naming the problem."""
    key = disk_cache.cache_key("photos", OPTIONS)
    disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key).get(0, 1)
    path = tmp_path / key / "0" / "1.npz"
    with np.load(path) as z:
        arrays = {k: z[k].copy() for k in z.files}
    if change == "other crop":
        arrays["image1"], arrays["image2"] = arrays["image1"][:16], arrays["image2"][:16]
    elif change == "other positives":
        arrays["matches"], arrays["valid"] = arrays["matches"][:8], arrays["valid"][:8]
    elif change == "nan image":
        arrays["image2"][3, 4, 1] = np.nan
    elif change == "image above 1":
        arrays["image1"][0, 0, 0] = 255.0
    else:
        arrays["matches"][int(np.argmax(arrays["valid"])), 2] = np.nan
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=r"source's|not finite|outside \[0, 1\]"):
        disk_cache.read_entry(path, OPTIONS["crop_hw"], OPTIONS["n_positives"])
    cached = disk_cache.CachedSource(build_source("photos", **OPTIONS), tmp_path, key)
    with pytest.warns(disk_cache.CacheWarning):
        same(cached.get(0, 1), build_source("photos", **OPTIONS).get(0, 1))
