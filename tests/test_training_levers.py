"""The levers of the training recipe beyond the paper: source mixtures, hard-negative
selection, learning curves; and the config checks that guard them."""

import functools
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpy_reference  # tests/ is on sys.path under pytest
import sand_jax
from sand_jax.evaluation import protocol
from sand_jax.data.mixture import Mixture
from sand_jax.data.record import PairRecord
from sand_jax.hard_negatives import hardest_negatives
from train.config import ConfigError, TrainConfig, parse_args, resolve
from train.data import build_training_source
from train.trainer import train_and_evaluate

# ------------------------------------------------------------------ mixtures


class _Tagged:
    """A fake source whose records say which source and index made them."""

    def __init__(self, tag: int):
        self.tag = tag

    def __len__(self):
        return 1

    def get(self, seed, index):
        image = np.full((4, 4, 3), self.tag / 10, np.float32)
        return PairRecord(image, image, np.full((2, 4), index, np.float32), np.ones(2, bool), seed)


def test_mixture_draws_each_source_with_its_weight_from_seed_and_index_only():
    mix = Mixture([_Tagged(1), _Tagged(2), _Tagged(3)], (0.2, 0.5, 0.3))
    n = 3000
    chosen = np.array([mix.choose(7, i) for i in range(n)])
    counts = np.bincount(chosen, minlength=3)
    # Binomial standard deviations are below 30 here: 5 sigma bounds.
    np.testing.assert_allclose(counts, [600, 1500, 900], atol=5 * np.sqrt(n * 0.25))
    again = Mixture([_Tagged(1), _Tagged(2), _Tagged(3)], (2, 5, 3))  # same weights, unnormalised
    assert [again.choose(7, i) for i in range(200)] == list(chosen[:200])
    assert [mix.choose(8, i) for i in range(200)] != list(chosen[:200])
    record = mix.get(7, 11)
    assert record.image1[0, 0, 0] == pytest.approx((chosen[11] + 1) / 10) and record.matches[0, 0] == 11


@pytest.mark.parametrize("weights, message", [((1.0,), "1 weight"), ((1.0, -1.0), ">= 0"), ((0.0, 0.0), "not all 0")])
def test_mixture_refuses_bad_weights(weights, message):
    with pytest.raises(ValueError, match=message):
        Mixture([_Tagged(1), _Tagged(2)], weights)


def test_config_builds_a_mixture_of_photos_and_scenes():
    config, _ = parse_args(["--data", "photos,scenes", "--data-weights", "0.3,0.7", "--crop-hw", "48,64",
                            "--positives", "64", "--min-positives", "8"])
    source = build_training_source(config)
    assert isinstance(source, Mixture)
    np.testing.assert_allclose(source.probabilities, [0.3, 0.7])
    records = [source.get(0, i) for i in range(4)]
    assert {r.image1.shape for r in records} == {(48, 64, 3)}


def test_data_stereo_is_the_scenes_seen_by_the_rectified_stereo_camera():
    """Every match of a --data stereo pair is on the same row (rectified views), the second
    point to the left of the first (positive disparity), unlike the other scene cameras."""
    config, _ = parse_args(["--data", "stereo", "--crop-hw", "48,64", "--positives", "64", "--min-positives", "8"])
    source = build_training_source(config)
    assert source.cameras == ("stereo",)
    for i in range(2):
        r = source.get(0, i)
        m = r.matches[r.valid]
        assert len(m) >= 8 and r.image1.shape == (48, 64, 3)
        np.testing.assert_allclose(m[:, 1], m[:, 3], atol=1e-3)
        assert np.all(m[:, 0] - m[:, 2] >= -1e-3)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--data", "photos,lidar"], "data: must be one or more distinct names"),
        (["--row-weight", "1"], "row-weight: needs --data stereo alone"),
        (["--data", "stereo", "--row-weight", "-1"], "row-weight: must be 0 \\(off\\) or positive"),
        (["--data", "stereo", "--row-weight", "1", "--row-disparities", "1"], "row-disparities: must be in 2..256"),
        (["--data", "stereo", "--row-weight", "1", "--row-temperature", "0"], "row-temperature: must be in"),
        (["--data", "stereo", "--row-census-radius", "2"], "row-census-radius: needs --row-weight above 0"),
        (["--data", "stereo", "--row-weight", "1", "--row-census-radius", "4"], "row-census-radius: must be 0"),
        (["--data", "photos,photos"], "data: must be one or more distinct names"),
        (["--data", "photos,scenes", "--data-weights", "1"], "data-weights: needs one weight per"),
        (["--data", "photos,scenes", "--data-weights", "0,0"], "data-weights: must be finite"),
        (["--hard-negatives", "5"], r"hard-negatives: must be 0 \(off\) or in --negatives..1024"),
        (["--eval-every", "-1"], "eval-every: must be non-negative"),
    ],
)
def test_bad_lever_settings_are_refused(flags, message):
    with pytest.raises(ConfigError, match=message):
        parse_args(flags)


# ------------------------------------------------------------------ hard negatives


def _reference_hardest(f1, f2, anchors, candidates, group_sizes, n):
    out = np.zeros(candidates.shape[:2] + (n, 2))
    start = 0
    for s, size in enumerate(group_sizes):
        for p in range(candidates.shape[1]):
            a = numpy_reference.bilinear(f1, *anchors[p])[start : start + size]
            d = [np.sum((numpy_reference.bilinear(f2, *c)[start : start + size] - a) ** 2) for c in candidates[s, p]]
            out[s, p] = candidates[s, p][np.argsort(d, kind="stable")[:n]]
        start += size
    return out


class HardNegativesTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_keeps_the_nearest_candidates_of_each_group(self):
        rng = np.random.default_rng(0)
        f1 = rng.normal(size=(9, 11, 5)).astype(np.float32)
        f2 = rng.normal(size=(9, 11, 5)).astype(np.float32)
        anchors = rng.uniform([0, 0], [10, 8], (6, 2)).astype(np.float32)
        candidates = rng.uniform([0, 0], [10, 8], (2, 6, 7, 2)).astype(np.float32)
        select = self.variant(functools.partial(hardest_negatives, group_sizes=(3, 2), n=3))
        kept = select(f1, f2, anchors, candidates)
        chex.assert_shape(kept, (2, 6, 3, 2))
        np.testing.assert_allclose(kept, _reference_hardest(f1, f2, anchors, candidates, (3, 2), 3))

    def test_selection_passes_no_gradient_and_refuses_bad_shapes(self):
        f = jnp.ones((5, 5, 4))
        cand = jnp.zeros((1, 3, 4, 2))

        def total(f1):
            return jnp.sum(hardest_negatives(f1, f, jnp.zeros((3, 2)), cand, group_sizes=(4,), n=2))

        chex.assert_trees_all_equal(jax.grad(total)(f), jnp.zeros_like(f))
        with self.assertRaisesRegex(ValueError, "group_sizes"):
            hardest_negatives(f, f, jnp.zeros((3, 2)), cand, group_sizes=(3,), n=2)
        with self.assertRaisesRegex(ValueError, r"n must be in \[1, K=4\]"):
            hardest_negatives(f, f, jnp.zeros((3, 2)), cand, group_sizes=(4,), n=5)


# ------------------------------------------------------------------ learning curves


def test_learning_curve_is_logged_at_step_zero_and_every_n_steps(tmp_path, monkeypatch):
    from sand_jax.data.homography import HomographyPairs

    # Tiny stand-ins for the held-out sets keep the test to one image size.
    tiny = HomographyPairs(["astronaut"], crop_hw=(32, 32), n_positives=16)
    monkeypatch.setattr(protocol, "heldout_sets", lambda n: {"middlebury": [tiny.get(1, 0)], "photos": [tiny.get(1, 1)]})
    config = resolve(TrainConfig(preset="32D-GL", crop_hw=(32, 32), positives=64, min_positives=8, negatives=4,
                                 steps=4, log_every=4, checkpoint_every=4, eval_points=16, eval_every=2,
                                 warmup_steps=1))
    monkeypatch.setattr("train.heldout.evaluate_heldout", lambda variables, config, log=print: {})
    run = tmp_path / "run"
    train_and_evaluate(config, run, log=lambda s: None)
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    curves = {m["step"]: m["heldout"] for m in lines if "heldout" in m}
    assert sorted(curves) == [0, 2, 4]
    assert set(curves[4]) == {"middlebury", "photos", "train"}
    # Independent: the step-4 checkpoint scored by the protocol directly gives the same figures.
    variables, _ = sand_jax.checkpoint.load(run)
    # Independent of the trainer's Model: the features themselves (the run has no l2_normalize).
    dense = lambda image: np.asarray(sand_jax.features(variables, image), np.float32)  # noqa: E731
    sets = {"middlebury": [tiny.get(1, 0)], "photos": [tiny.get(1, 1)],
            "train": protocol.source_set(build_training_source(config), 4)}
    direct = protocol.score(dense, sets, n_negatives=4)
    for name in sets:
        assert curves[4][name]["global_auc"] == pytest.approx(direct[name]["global_auc"])
        assert curves[4][name]["local_auc"] == pytest.approx(direct[name]["local_auc"])
    assert curves[0] != curves[4]


def test_config_sections_cover_every_field_and_refuse_unknown_names():
    import dataclasses

    from train.config import SECTIONS

    config = resolve(TrainConfig())
    names = [k for s in SECTIONS for k in config.section(s)]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(TrainConfig))  # each once
    assert config.step_key() == resolve(TrainConfig(seed=5, data="photos", eval_every=0)).step_key()
    assert config.step_key() != resolve(TrainConfig(learning_rate=1e-3)).step_key()
    with pytest.raises(ValueError, match="unknown config section 'loss'"):
        config.section("loss")


def test_hard_negatives_refuses_anchors_of_another_count():
    f = jnp.ones((5, 5, 4))
    with pytest.raises(ValueError, match=r"anchors must be \(N=3, 2\)"):
        hardest_negatives(f, f, jnp.zeros((2, 2)), jnp.zeros((1, 3, 4, 2)), group_sizes=(4,), n=2)
