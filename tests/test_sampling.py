"""sand_jax.data.sampling: the batch of a step from its global indices, deterministic skipping
with the documented candidate rule, and the refusals (no usable candidate, mixed sizes)."""

import time

import numpy as np
import pytest

from sand_jax.data.homography import HomographyPairs
from sand_jax.data.photos import TRAIN_PHOTOS
from sand_jax.data.record import DataError, PairRecord
from sand_jax.data.sampling import candidate_index, new_stats, sample_record, stack_records, usable_record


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


def reference_batch(source, seed, step, batch_size, min_positives=1, max_attempts=16):
    """The batch of ``step`` as the module docstring defines it: slot b takes the usable record
    of global sample ``step * batch_size + b``. The reference the grain pipeline is held to."""
    stats, indices, records = new_stats(), [], []
    for b in range(batch_size):
        used, record = sample_record(source, seed, step * batch_size + b, stats,
                                     min_positives=min_positives, max_attempts=max_attempts)
        indices.append(used)
        records.append(record)
    return stack_records(step, indices, records), stats


def test_the_candidate_rule_is_the_documented_one():
    assert candidate_index(3, 17, 0) == 17
    assert [candidate_index(3, 17, k) for k in (1, 2, 5)] == [replacement(3, 17, k) for k in (1, 2, 5)]


def test_batches_come_from_their_global_indices():
    for step in range(3):
        batch, stats = reference_batch(FakeSource(), 7, step, 3)
        np.testing.assert_array_equal(batch["index"], [3 * step, 3 * step + 1, 3 * step + 2])
        np.testing.assert_array_equal(batch["image1"][:, 0, 0, 0], 7000 + batch["index"])
        assert batch["image1"].shape == (3, 4, 5, 3) and batch["matches"].shape == (3, 8, 4)
        assert batch["valid"].dtype == bool and batch["num_available"].tolist() == [6, 6, 6]
        assert stats["skipped_corrupt"] == stats["skipped_few_positives"] == 0


def test_bad_records_are_skipped_deterministically_and_counted():
    r5 = replacement(0, 5, 1)
    src = FakeSource(corrupt={5, r5}, few={2})
    b0, s0 = reference_batch(src, 0, 0, 3, min_positives=3)
    assert b0["index"].tolist() == [0, 1, replacement(0, 2, 1)]
    assert s0["skipped_few_positives"] == 1 and s0["skipped_corrupt"] == 0
    b1, s1 = reference_batch(src, 0, 1, 3, min_positives=3)
    # 5 is corrupt and so is its first replacement: the second one is used.
    assert b1["index"].tolist() == [3, 4, replacement(0, 5, 2)]
    assert s1["skipped_corrupt"] == 2 and "corrupt image for index 5" in s1["errors"][0]
    assert usable_record(src, 0, 5, min_positives=3).image1[0, 0, 0] == replacement(0, 5, 2)


def test_exhausted_candidates_say_how_many_failed_and_why():
    src = FakeSource(corrupt={0, replacement(0, 0, 1)}, few={replacement(0, 0, 2)})
    with pytest.raises(DataError, match=r"no usable record for sample 0 after 3 candidates: 2 could not be read "
                                        r"\(last: index \d+: corrupt image.*; 1 had fewer than min_positives=3"):
        usable_record(src, 0, 0, min_positives=3, max_attempts=3)


def test_mixed_image_sizes_are_refused():
    src = FakeSource(sizes={1: (6, 5)})
    with pytest.raises(DataError, match="step 0: records of indices .* differ in image1 shape.*fixed crop"):
        reference_batch(src, 0, 0, 2)


def test_homography_pairs_are_sampled_as_the_source_gives_them():
    src = HomographyPairs(TRAIN_PHOTOS, crop_hw=(32, 48), n_positives=64, min_positives=16)
    batch, _ = reference_batch(src, 3, 0, 4, min_positives=16)
    assert batch["image1"].shape == (4, 32, 48, 3) and batch["valid"].sum(axis=1).min() >= 16
    np.testing.assert_array_equal(batch["image2"][2], src.get(3, 2).image2)
