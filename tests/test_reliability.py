"""The classes of failure of the adversarial pass (issue 16), one test per case or class.

Damaged, tampered or non-finite checkpoints; config values that must survive config.json;
refusals that must come before the first write; non-finite inputs at the library boundary;
padding rows that must not reach the loss; truncated images and non-rigid poses; small
error-path cases of the miner, the loader and the eval scripts. Nothing here trains (the
resume-after-damage test with a real run is in test_train.py); the checkpoints hold tiny
pytrees, so nothing but the one network ``init`` of the eval test is compiled.
"""

import dataclasses
import json
import math
import shutil
import sys
import types
import typing
from pathlib import Path

import cv2
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from hypothesis import given, settings

import sand_jax
from sand_jax import checkpoint, losses, mining, models
from sand_jax.checkpoint import CheckpointError
from sand_jax.data import formats
from sand_jax.data.sampling import usable_record
from sand_jax.data.record import DataError, PairRecord
from train import main as train_main
from train.config import ConfigError, TrainConfig, dumps, from_json, resolve, validate
from train.rundir import CORRUPT_SUBDIR, prepare_workdir, restore_latest_intact, trim_metrics

from test_error_paths import snapshot, tiny_variables

# --------------------------------------------------------------------------------------------
# checkpoints: checksums, partial restore, fallback


def tiny_state(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed + 100)
    return {"variables": tiny_variables(seed),
            "opt_state": {"mu": rng.standard_normal((64, 64)).astype(np.float32)},
            "step": np.int32(seed)}


def write_state(run: Path, step: int, state: dict) -> None:
    mngr = checkpoint.manager(run, keep=None)
    try:
        checkpoint.write_step(mngr, step, state, checkpoint.checkpoint_config({}, state["variables"]))
    finally:
        mngr.close()


def abstract_of(state: dict):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), state)


def checksum_file(run: Path, step: int) -> Path:
    return run / "checkpoints" / str(step) / "checksums" / "metadata"


def tamper_checksum(run: Path, step: int, prefix: str) -> str:
    """Changes the saved digest of the first array under ``prefix``; returns its path."""
    path = checksum_file(run, step)
    sums = json.loads(path.read_text())
    key = next(k for k in sorted(sums) if k.startswith(prefix))
    sums[key] = "0" * len(sums[key])
    path.write_text(json.dumps(sums))
    return key


def data_files(step_dir: Path) -> list[Path]:
    """Orbax's OCDBT data files of a step (small arrays are stored inline in its B-tree
    nodes, which live in these folders too)."""
    return [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]


def test_checksums_are_blake2_digests_of_each_array():
    import hashlib

    tree = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": {"c": np.int32(7)}}
    sums = checkpoint.tree_checksums(tree)
    assert set(sums) == {"a", "b/c"}
    h = hashlib.blake2b(digest_size=16)
    h.update(b"<f4(2, 3)")
    h.update(tree["a"].tobytes())
    assert sums["a"] == h.hexdigest()
    one_ulp = tree["a"].copy()
    one_ulp[1, 2] = np.nextafter(one_ulp[1, 2], np.float32(10))
    changed = checkpoint.tree_checksums({**tree, "a": one_ulp})
    assert changed["a"] != sums["a"] and changed["b/c"] == sums["b/c"]


def test_a_damaged_optimiser_state_does_not_stop_loading_the_weights(tmp_path):
    run = tmp_path / "run"
    state = tiny_state()
    write_state(run, 1, state)
    key = tamper_checksum(run, 1, "opt_state/")
    variables, _ = checkpoint.load(run)  # reads and verifies only the variables
    np.testing.assert_array_equal(variables["params"]["final"]["kernel"],
                                  state["variables"]["params"]["final"]["kernel"])
    mngr = checkpoint.manager(run, read_only=True)
    with pytest.raises(CheckpointError, match=f"{key} does not match its saved checksum"):
        checkpoint.read_step(mngr, 1, abstract_of(state))
    mngr.close()


def test_a_damaged_weight_is_an_error_not_weights(tmp_path):
    run = tmp_path / "run"
    write_state(run, 1, tiny_state())
    key = tamper_checksum(run, 1, "variables/")
    with pytest.raises(CheckpointError, match=f"step 1: {key} does not match its saved checksum"):
        checkpoint.load(run)


def test_flipped_bytes_in_the_files_are_an_error(tmp_path):
    run = tmp_path / "run"
    checkpoint.save(run, tiny_variables(), {}, step=1)
    for target in data_files(run / "checkpoints" / "1"):
        data = bytearray(target.read_bytes())
        for i in range(len(data) // 2, len(data) // 2 + 8):
            data[i] ^= 0x5A
        target.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as info:
        checkpoint.load(run)
    assert len(str(info.value).splitlines()) == 1 and len(str(info.value)) < 600


def test_a_truncated_file_is_a_one_line_error_and_silences_only_closed_loop_noise(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    run = tmp_path / "run"
    checkpoint.save(run, tiny_variables(), {}, step=1)
    for target in data_files(run / "checkpoints" / "1"):
        target.write_bytes(target.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="step 1: cannot restore its variables") as info:
        checkpoint.load(run)
    assert len(str(info.value).splitlines()) == 1 and "TensorStore details" not in str(info.value)
    # TensorStore's reads still in flight end in the closed event loop: those reports are
    # dropped, every other unraisable error still reaches the previous hook.
    noise = types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed"))
    other = types.SimpleNamespace(exc_value=RuntimeError("something else"))
    seen.clear()  # reports of an earlier test's reads may have arrived before the filter
    sys.unraisablehook(noise)
    sys.unraisablehook(other)
    assert seen == [other]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_saved_weights_are_refused(bad, tmp_path):
    variables = tiny_variables()
    variables["params"]["conv"]["kernel"][0, 0, 0, 0] = bad
    with pytest.raises(CheckpointError, match="refusing to save step 1: variables/params/conv/kernel holds non-finite"):
        checkpoint.save(tmp_path / "refused", variables, {}, step=1)
    assert not (tmp_path / "refused").exists()
    # write_step refuses them too (every trainer's guard) ...
    with pytest.raises(checkpoint.NonFiniteStateError, match="variables/params/conv/kernel"):
        write_state(tmp_path / "refused2", 1, {"variables": variables})
    # ... so written by other means (Orbax directly; the digest matches: saved so), loading
    # refuses them.
    state = {"variables": variables}
    mngr = checkpoint.manager(tmp_path / "run", keep=None)
    try:
        mngr.save(1, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            config=ocp.args.JsonSave(checkpoint.checkpoint_config({}, variables)),
            checksums=ocp.args.JsonSave(checkpoint.tree_checksums(state)),
        ))
        mngr.wait_until_finished()
    finally:
        mngr.close()
    with pytest.raises(CheckpointError, match="variables/params/conv/kernel holds non-finite"):
        checkpoint.load(tmp_path / "run")


def test_resume_falls_back_to_the_newest_intact_step_and_keeps_the_damaged_one(tmp_path):
    run = tmp_path / "run"
    for step in (1, 2, 3):
        write_state(run, step, tiny_state(step))
    tamper_checksum(run, 3, "opt_state/")
    damaged = snapshot(run / "checkpoints" / "3")
    log = []
    step, state = restore_latest_intact(run, abstract_of(tiny_state()), log.append)
    assert step == 2 and int(state["step"]) == 2
    np.testing.assert_array_equal(state["opt_state"]["mu"], tiny_state(2)["opt_state"]["mu"])
    assert not (run / "checkpoints" / "3").exists()
    assert snapshot(run / CORRUPT_SUBDIR / "3") == damaged  # moved, byte for byte
    assert len(log) == 1 and "step 3 is damaged" in log[0] and "opt_state/mu" in log[0]
    # A second damage of the same step number is kept beside the first one.
    write_state(run, 3, tiny_state(3))
    tamper_checksum(run, 3, "variables/")
    restore_latest_intact(run, abstract_of(tiny_state()), log.append)
    assert (run / CORRUPT_SUBDIR / "3.2").is_dir() and (run / CORRUPT_SUBDIR / "3").is_dir()


def test_resume_without_any_intact_step_is_refused_and_moves_nothing(tmp_path):
    run = tmp_path / "run"
    for step in (1, 2):
        write_state(run, step, tiny_state(step))
        tamper_checksum(run, step, "opt_state/")
    before = snapshot(run)
    with pytest.raises(CheckpointError, match="no intact checkpoint.*nothing was changed"):
        restore_latest_intact(run, abstract_of(tiny_state()), lambda s: None)
    assert snapshot(run) == before


def test_metrics_are_trimmed_to_the_restored_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    lines = [{"step": 0, "heldout": {}}, {"step": 10}, {"step": 20}, {"step": 30}]
    text = "".join(json.dumps(x) + "\n" for x in lines) + '{"step": 4'  # cut by a kill
    path.write_text(text)
    trim_metrics(path, 20)
    assert [json.loads(x)["step"] for x in path.read_text().splitlines()] == [0, 10, 20]
    trim_metrics(path, 0)  # nothing restored: the whole run is redone
    assert path.read_text() == ""


# --------------------------------------------------------------------------------------------
# load_torch / published state dicts


def test_state_dicts_with_bad_keys_or_values_are_named():
    ok = np.zeros((4, 32, 1, 1), np.float32)
    with pytest.raises(CheckpointError, match="keys must be strings; got 3"):
        checkpoint.variables_from_state_dict({3: ok, "final.weight": ok})
    with pytest.raises(CheckpointError, match="final.weight has dtype complex64"):
        checkpoint.variables_from_state_dict({"final.weight": ok.astype(np.complex64)})
    with pytest.raises(CheckpointError, match="final.weight has dtype <U"):
        checkpoint.variables_from_state_dict({"final.weight": np.array("x")})
    with pytest.raises(CheckpointError, match="branch.final.weight holds non-finite"):
        checkpoint.variables_from_state_dict({"branch.final.weight": np.full_like(ok, np.nan)})


def test_load_torch_errors_are_one_line(tmp_path):
    torch = pytest.importorskip("torch")
    nan = tmp_path / "nan.pt"
    torch.save({"model": {"final.weight": torch.full((4, 32, 1, 1), float("nan"))}}, nan)
    with pytest.raises(CheckpointError, match="final.weight holds non-finite"):
        checkpoint.load_torch(nan)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    with pytest.raises(CheckpointError, match="not a loadable PyTorch weights file") as info:
        checkpoint.load_torch(garbage)
    assert len(str(info.value).splitlines()) == 1


# --------------------------------------------------------------------------------------------
# the config: every value round-trips through config.json


def _values(tp):
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if args[-1] is Ellipsis:
            return st.lists(_values(args[0]), max_size=4).map(tuple)
        return st.tuples(*(_values(a) for a in args))
    return {
        int: st.integers(-2**40, 2**40),
        float: st.floats(allow_nan=False) | st.sampled_from([math.inf, -math.inf, 0.0, -0.0]),
        bool: st.booleans(),
        str: st.text(max_size=8),
    }[tp]


HINTS = typing.get_type_hints(TrainConfig)


@settings(max_examples=60, deadline=None)
@given(st.fixed_dictionaries({f.name: _values(HINTS[f.name]) for f in dataclasses.fields(TrainConfig)}))
def test_every_config_value_round_trips_through_config_json(values):
    config = TrainConfig(**values)
    back = from_json(json.loads(dumps(config)))
    assert back == config
    assert all(type(getattr(back, k)) is type(v) for k, v in values.items())


def test_nan_round_trips_too():
    back = from_json(json.loads(dumps(TrainConfig(learning_rate=math.nan))))
    assert math.isnan(back.learning_rate)


def test_a_config_json_with_a_wrong_type_is_a_config_error(tmp_path):
    config = resolve(TrainConfig())
    (tmp_path / "config.json").write_text(json.dumps({"kind": "sand", **config.to_json(), "steps": "200"}))
    with pytest.raises(ConfigError, match="not a sand-jax training config.*steps: expected int"):
        prepare_workdir(config, tmp_path)


def test_an_inf_grad_clip_resumes(tmp_path):
    config = resolve(TrainConfig(grad_clip=math.inf))
    assert prepare_workdir(config, tmp_path / "run") is False
    assert json.loads((tmp_path / "run" / "config.json").read_text())["grad_clip"] == "inf"
    assert prepare_workdir(config, tmp_path / "run") is True  # the same config: resumed


@pytest.mark.parametrize("overrides, field", [
    ({"seed": -1}, "seed"), ({"seed": 2**32}, "seed"), ({"seed": 99999999999999999999}, "seed"),
    ({"descriptor_init_scale": math.inf}, "descriptor-init-scale"),
    ({"weight_decay": math.inf}, "weight-decay"), ({"augment": math.nan}, "augment"),
    ({"margins": (0.5, math.inf)}, "margins"), ({"depth_scale": -1.0}, "depth-scale"),
])
def test_out_of_range_values_are_refused(overrides, field):
    with pytest.raises(ConfigError, match=f"^{field}: "):
        validate(dataclasses.replace(resolve(TrainConfig()), **overrides))


def test_the_seed_range_is_that_of_jax_keys():
    validate(dataclasses.replace(resolve(TrainConfig()), seed=2**32 - 1))
    with pytest.raises(ValueError, match="seed"):
        models.run_keys(2**32)


# --------------------------------------------------------------------------------------------
# the command line refuses before it writes


def run_main(argv, capsys) -> tuple[int, str]:
    code = train_main.main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


TINY_ARGS = ["--steps", "1", "--crop-hw", "32,32", "--positives", "64", "--min-positives", "8",
             "--eval-points", "0", "--data", "photos"]


def test_a_workdir_under_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    code, err = run_main([*TINY_ARGS, "--workdir", str(tmp_path / "notes.txt" / "run")], capsys)
    assert code == 2 and "notes.txt is a file" in err and len(err.splitlines()) == 1
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_tensorboard_without_tensorboardx_is_refused_first(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import fails
    code, err = run_main([*TINY_ARGS, "--tensorboard", "true", "--workdir", str(tmp_path / "r")], capsys)
    assert code == 2 and "tensorboardX" in err and not (tmp_path / "r").exists()


def _disparity_set(root: Path, hw=(24, 40)) -> None:
    rng = np.random.default_rng(0)
    for d in ("image_2", "image_3"):
        formats.write_image(root / d / "000000_10.png", rng.uniform(size=(*hw, 3)))
    formats.write_kitti_disparity(root / "disp_noc_0" / "000000_10.png", np.full(hw, 2.0))


def test_a_crop_larger_than_every_image_is_refused_before_writing(tmp_path, capsys):
    _disparity_set(tmp_path / "data")
    argv = [*TINY_ARGS[:-2], "--data", "disparity", "--data-root", str(tmp_path / "data"),
            "--crop-hw", "64,64", "--workdir", str(tmp_path / "run")]
    code, err = run_main(argv, capsys)
    assert code == 2 and "no usable record" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_an_all_corrupt_data_set_is_refused_before_writing(tmp_path, capsys):
    _disparity_set(tmp_path / "data")
    (tmp_path / "data" / "image_3" / "000000_10.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    argv = [*TINY_ARGS[:-2], "--data", "disparity", "--data-root", str(tmp_path / "data"),
            "--crop-hw", "16,16", "--workdir", str(tmp_path / "run")]
    code, err = run_main(argv, capsys)
    assert code == 2 and "16 could not be read" in err and "image_3/000000_10.png" in err, err
    assert not (tmp_path / "run").exists()


def test_png_depth_trains_from_the_command_line_with_depth_scale(tmp_path):
    from sand_jax.data.synthetic import write_synthetic_depth_pose
    from train.data import build_training_source

    synth = write_synthetic_depth_pose(tmp_path / "depth", n_frames=2, image_hw=(32, 48), supersample=1)
    base = dict(data="depth", data_root=str(synth.root), crop_hw=(16, 16), positives=64, min_positives=1)
    with pytest.raises(ConfigError, match="PNG depth needs depth_scale"):
        build_training_source(resolve(TrainConfig(**base)))
    source = build_training_source(resolve(TrainConfig(**base, depth_scale=500.0)))
    assert source.depth_scale == 500.0
    assert np.count_nonzero(source.get(0, 0).valid) > 0


class _Records:
    def __init__(self, fail: bool):
        self.fail = fail

    def __len__(self):
        return 4

    def get(self, seed, index):
        if self.fail:
            raise DataError(f"record {index} is unreadable")
        image = np.zeros((16, 16, 3), np.float32)
        return PairRecord(image, image, np.full((8, 4), np.nan, np.float32), np.zeros(8, bool), 0)


def test_the_loader_says_why_no_record_was_usable():
    with pytest.raises(DataError, match="4 could not be read .last: index \\d+: record \\d+ is unreadable.$"):
        usable_record(_Records(fail=True), 0, 0, min_positives=1, max_attempts=4)
    # All-NaN flow: every record reads but has no valid match.
    with pytest.raises(DataError, match="0 could not be read; 4 had fewer than min_positives=1 valid"):
        usable_record(_Records(fail=False), 0, 0, min_positives=1, max_attempts=4)


# --------------------------------------------------------------------------------------------
# the library boundary: non-finite inputs, padding rows, the miner


def test_features_refuses_out_of_range_and_non_finite_images():
    from test_api import _shared  # the network and image size test_api compiled already

    variables, rgb, _ = _shared()
    scaled = rgb.copy()
    scaled[0] = 255.0  # 0..255 floats
    with pytest.raises(ValueError, match=r"in \[0, 1\]; got \[\d.*, 255\]"):
        sand_jax.features(variables, scaled)
    bad = rgb.copy()
    bad[3, 4, 1] = np.inf
    with pytest.raises(ValueError, match="images: hold non-finite"):
        sand_jax.features(variables, bad)
    broken = jax.tree.map(lambda x: x, variables)
    broken["params"]["final"]["kernel"] = broken["params"]["final"]["kernel"].at[0, 0, 0, 0].set(jnp.nan)
    with pytest.raises(ValueError, match="variables: the network weights hold non-finite"):
        sand_jax.features(broken, rgb)
    # Under a transformation the values are unknown: only shapes are checked.
    assert jax.eval_shape(sand_jax.features, variables, bad).shape == (*rgb.shape[:2], 4)


def test_nan_in_padding_rows_reaches_neither_the_loss_nor_its_gradient():
    rng = np.random.default_rng(0)
    f1, f2 = (jnp.asarray(rng.standard_normal((12, 14, 6)), jnp.float32) for _ in range(2))
    matches = rng.uniform(1, 10, (5, 4)).astype(np.float32)
    negatives = rng.uniform(1, 10, (2, 5, 3, 2)).astype(np.float32)
    valid = np.array([True, True, True, False, False])
    poisoned_m, poisoned_n = matches.copy(), negatives.copy()
    poisoned_m[3] = np.nan
    poisoned_n[:, 4] = np.nan

    def loss(f1, m, v, n):
        return losses.hierarchical_contrastive(f1, f2, m, v, n, margins=(0.5, 0.3))[0]

    # The reference: the same loss on the valid rows alone.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    want, want_grad = value_and_grad(f1, matches[:3], valid[:3], negatives[:, :3])
    got, grad = value_and_grad(f1, poisoned_m, valid, poisoned_n)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, want_grad, rtol=1e-5, atol=1e-7)


def test_the_miner_refuses_no_strategies_and_poisons_a_traced_impossible_annulus():
    key = jax.random.key(0)
    points = jnp.array([[5.0, 5.0]])
    with pytest.raises(ValueError, match="at least one"):
        mining.mine(key, points, (16, 16), [], n=2)
    with pytest.raises(ValueError, match="0 <= alpha < beta"):
        mining.annulus(key, points, (16, 16), alpha=jnp.float32(9), beta=jnp.float32(3), n=2)
    draw = jax.jit(lambda a, b: mining.annulus(key, points, (16, 16), alpha=a, beta=b, n=2))
    assert np.all(np.isnan(draw(9.0, 3.0)))
    assert np.all(np.isfinite(draw(0.0, 3.0)))


# --------------------------------------------------------------------------------------------
# data files


def test_a_truncated_jpeg_is_an_error(tmp_path):
    image = (np.random.default_rng(0).uniform(size=(64, 64, 3)) * 255).astype(np.uint8)
    path = tmp_path / "a.jpg"
    cv2.imwrite(str(path), image)
    data = path.read_bytes()
    assert formats.read_image(path).shape == (64, 64, 3)
    (tmp_path / "padded.jpg").write_bytes(data + b"\x00" * 10)  # zero padding is harmless
    formats.read_image(tmp_path / "padded.jpg")
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated JPEG .*cut.jpg"):
        formats.read_image(tmp_path / "cut.jpg")


def test_kitti_poses_must_be_rigid(tmp_path):
    good = np.eye(4)[None].repeat(2, 0)
    good[1, :3, 3] = [0.1, 0.0, 1.0]
    formats.write_kitti_poses(tmp_path / "ok.txt", good)
    np.testing.assert_allclose(formats.read_kitti_poses(tmp_path / "ok.txt"), good)
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + " ".join(["3"] * 12) + "\n")
    with pytest.raises(DataError, match="bad.txt:2: not a rigid transform"):
        formats.read_kitti_poses(tmp_path / "bad.txt")
    mirror = np.diag([-1.0, 1, 1, 1])  # orthonormal but a reflection
    formats.write_kitti_poses(tmp_path / "mirror.txt", mirror[None])
    with pytest.raises(DataError, match="mirror.txt:1: not a rigid"):
        formats.read_kitti_poses(tmp_path / "mirror.txt")


# --------------------------------------------------------------------------------------------
# eval scripts


def test_eval_out_is_checked_before_evaluating(tmp_path, capsys, monkeypatch):
    from eval import common, distances

    def fail(*a, **k):
        raise AssertionError("evaluated before checking --out")

    monkeypatch.setattr(common, "heldout_records", fail)
    (tmp_path / "file").write_text("mine")
    code = distances.main(["random:4", "--out", str(tmp_path / "file")])
    err = capsys.readouterr().err
    assert code == 2 and "exists and is not a folder" in err
    assert (tmp_path / "file").read_text() == "mine"


@pytest.mark.parametrize("spec", ["", "G=", "init:", "G=init:", " "])
def test_empty_model_specs_are_refused(spec, capsys):
    from eval import distances

    code = distances.main([spec, "--no-homography"])
    assert code == 2 and "empty MODEL" in capsys.readouterr().err


def test_init_of_a_run_with_inf_grad_clip(tmp_path):
    from eval import common

    # 8 channels and seed 3, as test_eval_scripts: the initialiser compiled there is reused.
    config = resolve(TrainConfig(n_dims=8, grad_clip=math.inf, seed=3)).to_json()
    variables = tiny_variables()
    variables["params"]["final"]["kernel"] = np.zeros((1, 1, 8, 8), np.float32)
    checkpoint.save(tmp_path / "run", variables, config, step=2)
    model = common.load_model(f"init:{tmp_path / 'run'}")
    init_key, _ = models.run_keys(3)
    want = models.initial_variables(init_key, 8, descriptor_init_scale=config["descriptor_init_scale"])
    np.testing.assert_array_equal(model.variables["params"]["final"]["kernel"],
                                  want["params"]["final"]["kernel"])


def test_sample_refuses_non_finite_points_outside_transformations():
    dense = jnp.arange(2 * 3 * 2, dtype=jnp.float32).reshape(2, 3, 2)
    np.testing.assert_allclose(sand_jax.sample(dense, np.array([[1.0, 1.0]])), [[8.0, 9.0]])
    with pytest.raises(ValueError, match="points: hold non-finite"):
        sand_jax.sample(dense, np.array([[1.0, np.nan]]))
    assert jax.eval_shape(sand_jax.sample, dense, jnp.zeros((4, 2))).shape == (4, 2)


def test_eval_refuses_to_tabulate_non_finite_descriptors(monkeypatch):
    from eval import common

    from sand_jax import models

    model = models.Model(None, "run", "x", "overflowing", {}, (4,))
    monkeypatch.setattr(models.Model, "dense", lambda self, image, **k: np.full((*image.shape[:2], 4), np.inf, np.float32))
    with pytest.raises(common.EvalError, match="overflowing: the network produced non-finite"):
        common.dense(model, np.zeros((8, 8, 3), np.float32))


def test_a_failed_distributed_initialisation_is_refused_before_writing(tmp_path, capsys, monkeypatch):
    def no_coordinator(**kwargs):
        raise ValueError("coordinator_address should be defined.")

    monkeypatch.setattr(jax.distributed, "initialize", no_coordinator)
    code, err = run_main([*TINY_ARGS, "--distributed", "true", "--workdir", str(tmp_path / "r")], capsys)
    assert code == 2 and "distributed: jax.distributed.initialize() failed: coordinator" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("margins", [(0.5, np.nan), (0.5, -0.1), (np.inf, 0.3)])
def test_the_loss_refuses_non_finite_or_negative_margins(margins):
    f = jnp.zeros((4, 4, 2))
    with pytest.raises(ValueError, match="margins must be finite and non-negative"):
        losses.hierarchical_contrastive(f, f, jnp.zeros((1, 4)), jnp.ones(1, bool),
                                        jnp.zeros((2, 1, 1, 2)), margins=margins)


def test_a_damaged_latest_step_names_the_earlier_ones_for_evaluation(tmp_path):
    run = tmp_path / "run"
    for step in (1, 2):
        write_state(run, step, tiny_state(step))
    tamper_checksum(run, 2, "variables/")
    with pytest.raises(CheckpointError, match=r"step 2: .*checksum.*earlier saved steps: \[1\]"):
        checkpoint.load(run)
    variables, config = checkpoint.load(run / "checkpoints" / "1")
    assert config["step"] == 1


@pytest.mark.parametrize("damage, reason", [
    (lambda step: shutil.rmtree(step / "checksums"), "its checksums are missing"),
    (lambda step: (step / "checksums" / "metadata").write_text("[1, 2"), "cannot read its checksums"),
    (lambda step: (step / "config" / "metadata").write_text("{"), "cannot read its config"),
    (lambda step: shutil.rmtree(step / "state"), "cannot restore the state"),
    (lambda step: (step / "state" / "manifest.ocdbt").write_bytes(b"\0" * 10), "cannot restore the state"),
])
def test_every_kind_of_damage_to_the_latest_step_falls_back(damage, reason, tmp_path):
    run = tmp_path / "run"
    for step in (1, 2):
        write_state(run, step, tiny_state(step))
    damage(run / "checkpoints" / "2")
    log = []
    step, _ = restore_latest_intact(run, abstract_of(tiny_state()), log.append)
    assert step == 1 and reason in log[0], log
