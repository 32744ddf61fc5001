"""Loader: deterministic resumable batches, deterministic skipping, prefetch overlap."""

import itertools
import time

import numpy as np
import pytest

from sand_jax.data.homography import HomographyPairs
from sand_jax.data.loader import Loader
from sand_jax.data.photos import TRAIN_PHOTOS
from sand_jax.data.record import DataError, PairRecord


class FakeSource:
    """Records that encode (seed, index) in their pixels; some indices are bad."""

    def __init__(self, corrupt=(), few=(), delay=0.0, hw=(4, 5), sizes=None):
        self.corrupt, self.few, self.delay, self.hw, self.sizes = set(corrupt), set(few), delay, hw, sizes
        self.calls = []

    def __len__(self):
        return 1000

    def get(self, seed, index):
        self.calls.append(index)
        if self.delay:
            time.sleep(self.delay)
        if index in self.corrupt:
            raise DataError(f"corrupt image for index {index}")
        hw = self.sizes.get(index, self.hw) if self.sizes else self.hw
        image = np.full((*hw, 3), seed * 1000 + index, np.float32)
        valid = np.zeros(8, bool)
        valid[: 1 if index in self.few else 6] = True
        return PairRecord(image, image + 1, np.zeros((8, 4), np.float32), valid, int(valid.sum()))


def replacement(seed, index, attempt):
    """The documented candidate rule, transcribed."""
    return int(np.random.default_rng([seed, index, attempt]).integers(0, 2**62))


def take(loader, n):
    with loader:
        return list(itertools.islice(loader, n))


def test_batches_come_from_their_global_indices():
    out = take(Loader(FakeSource(), seed=7, batch_size=3, prefetch=2), 4)
    for step, (s, batch, stats) in enumerate(out):
        assert s == step
        np.testing.assert_array_equal(batch["index"], [3 * step, 3 * step + 1, 3 * step + 2])
        np.testing.assert_array_equal(batch["image1"][:, 0, 0, 0], 7000 + batch["index"])
        assert batch["image1"].shape == (3, 4, 5, 3) and batch["matches"].shape == (3, 8, 4)
        assert batch["valid"].dtype == bool and batch["num_available"].tolist() == [6, 6, 6]
        assert stats["skipped_corrupt"] == stats["skipped_few_positives"] == 0
        assert stats["data_seconds"] >= 0 and stats["wait_seconds"] >= 0


def test_resume_and_prefetch_do_not_change_batches():
    full = take(Loader(FakeSource(corrupt={5}), seed=1, batch_size=2, prefetch=2), 6)
    resumed = take(Loader(FakeSource(corrupt={5}), seed=1, batch_size=2, prefetch=0, start_step=3), 3)
    for (s1, b1, _), (s2, b2, _) in zip(full[3:], resumed):
        assert s1 == s2
        for k in b1:
            np.testing.assert_array_equal(b1[k], b2[k])


def test_bad_records_are_skipped_deterministically_and_counted():
    r5 = replacement(0, 5, 1)
    src = FakeSource(corrupt={5, r5}, few={2})
    batches = take(Loader(src, seed=0, batch_size=3, prefetch=0, min_positives=3), 2)
    _, b0, s0 = batches[0]
    assert b0["index"].tolist() == [0, 1, replacement(0, 2, 1)]
    assert s0["skipped_few_positives"] == 1 and s0["skipped_corrupt"] == 0
    _, b1, s1 = batches[1]
    # 5 is corrupt and so is its first replacement: the second one is used.
    assert b1["index"].tolist() == [3, 4, replacement(0, 5, 2)]
    assert s1["skipped_corrupt"] == 2 and "corrupt image for index 5" in s1["errors"][0]


def test_exhausted_candidates_raise_through_the_thread():
    class AllBad(FakeSource):
        def get(self, seed, index):
            raise DataError(f"bad {index}")

    loader = Loader(AllBad(), seed=0, batch_size=1, prefetch=1, max_attempts=3)
    with pytest.raises(DataError, match="no usable record for sample 0 after 3 candidates"):
        next(loader)
    loader.close()


def test_mixed_image_sizes_are_refused():
    src = FakeSource(sizes={1: (6, 5)})
    with pytest.raises(DataError, match="differ in image1 shape.*fixed crop"):
        take(Loader(src, seed=0, batch_size=2, prefetch=0), 1)


def test_num_steps_and_bad_arguments():
    assert [s for s, _, _ in Loader(FakeSource(), seed=0, batch_size=1, start_step=2, num_steps=3)] == [2, 3, 4]
    with pytest.raises(ValueError, match="batch_size"):
        Loader(FakeSource(), seed=0, batch_size=0)


def test_prefetch_overlaps_preparation_with_the_consumer():
    delay, steps = 0.03, 6  # 2 records per batch: 0.06 s to prepare, 0.06 s to "train".
    start = time.perf_counter()
    with Loader(FakeSource(delay=delay), seed=0, batch_size=2, prefetch=2, num_steps=steps) as loader:
        waits = []
        for _, _, stats in loader:
            waits.append(stats["wait_seconds"])
            time.sleep(2 * delay)
    elapsed = time.perf_counter() - start
    serial = steps * 4 * delay
    assert elapsed < 0.8 * serial, (elapsed, serial)
    assert np.median(waits[1:]) < delay


def test_loader_on_homography_pairs():
    src = HomographyPairs(TRAIN_PHOTOS, crop_hw=(32, 48), n_positives=64, min_positives=16)
    (step, batch, stats), = take(Loader(src, seed=3, batch_size=4, min_positives=16), 1)
    assert batch["image1"].shape == (4, 32, 48, 3) and batch["valid"].sum(axis=1).min() >= 16
    np.testing.assert_array_equal(batch["image2"][2], src.get(3, 2).image2)
