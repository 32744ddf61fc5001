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
