"""The held-out protocol shared by training and evaluation (``sand_jax.evaluation.protocol``)."""

import numpy as np
import pytest

from eval import common
from eval import distances as distances_script
from sand_jax import checkpoint, models
from sand_jax.evaluation import protocol
from sand_jax.data.homography import HomographyPairs


def test_channel_groups_of_saved_configs():
    # A run's identity lives in sand_jax.models; the protocol scores runs grouped by it.
    assert models.channel_groups({"strategies": ["G", "I", "L"]}, 32) == ((11, 11, 10), ("G", "I", "L"))
    assert models.channel_groups({}, 8) == ((8,), ())
    assert models.channel_groups({"strategies": ["G"] * 9}, 8) == ((8,), ())  # more groups than channels


def test_source_sets_use_the_evaluation_seed_not_the_training_one():
    source = HomographyPairs(["astronaut"], crop_hw=(24, 24), n_positives=8)
    records = protocol.source_set(source, 2)
    np.testing.assert_array_equal(records[1].image1, source.get(protocol.EVAL_SEED, 1).image1)
    assert not np.array_equal(records[1].image1, source.get(0, 1).image1)


def test_init_of_a_run_whose_config_lacks_its_seed_is_a_one_line_error(tmp_path, capsys):
    variables = models.random_variables(8, 0)  # the n_dims test_eval_scripts compiles too
    run = tmp_path / "run"
    checkpoint.save(run, variables, {"n_dims": 8, "strategies": ["G"]}, step=1)  # no "seed"
    with pytest.raises(common.EvalError, match=r"the run's config cannot be rebuilt \(KeyError: 'seed'\)"):
        common.load_model(f"init:{run}")
    assert distances_script.main([f"init:{run}", "--no-baselines"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m eval.distances: error:") and "\n" not in err


def test_middlebury_all_gt_set_keeps_occluded_pixels_inside_the_margin():
    import skimage.data

    from sand_jax.data.middlebury import MIDDLEBURY_DOFFS, MiddleburySource

    records = protocol.middlebury_all_gt_set(5000)
    assert [r.image1.shape for r in records] == [(250, 370, 3)] * 2
    m = records[0].matches[records[0].valid]
    assert len(m) == 5000
    assert m.min() >= protocol.ALL_GT_MARGIN and (m[:, [0, 2]] <= 369 - 20).all() and (m[:, [1, 3]] <= 249 - 20).all()
    np.testing.assert_array_equal(records[1].matches[records[1].valid], m[:, [2, 3, 0, 1]])
    # By hand: every left pixel with a finite positive disparity whose match lies in the image
    # (no occlusion test), scaled to half size with the pixel-centre convention, 20 px inside
    # both images.
    _, _, disparity = skimage.data.stereo_motorcycle()
    ys, xs = np.nonzero(np.isfinite(disparity) & (disparity > 0))
    d = disparity[ys, xs]
    h, w = disparity.shape
    c = np.stack([xs, ys, xs - d, ys], 1).astype(np.float64)
    c = c[(c[:, 2] >= 0) & (c[:, 2] <= w - 1)]
    c = (c + 0.5) * np.array([370 / w, 250 / h, 370 / w, 250 / h]) - 0.5  # 500x741 -> 250x370
    inside = np.all((c >= 20) & (c <= np.array([369, 249, 369, 249]) - 20), axis=1)
    everything = MiddleburySource(scale=0.5, n_positives=300_000, include_occluded=True, margin=20).get(0, 0)
    assert everything.num_available == inside.sum()
    occluded_dropped = MiddleburySource(scale=0.5, n_positives=300_000, margin=20).get(0, 0)
    assert occluded_dropped.num_available < everything.num_available
    assert MIDDLEBURY_DOFFS > 0
