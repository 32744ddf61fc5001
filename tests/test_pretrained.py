"""Shipped weights (sand_jax.pretrained): packing, loading, digests, the pretrained:NAME spec."""

import json
import re

import numpy as np
import pytest

from sand_jax import models, pretrained


def fake_variables(n_dims=5, scale=1.0):
    rng = np.random.default_rng(0)
    return {
        "params": {
            "conv1": {"kernel": (rng.normal(size=(3, 3, 3, 4)) * scale).astype(np.float32)},
            "final": {"kernel": rng.normal(size=(1, 1, 4, n_dims)).astype(np.float32),
                      "bias": np.zeros(n_dims, np.float32)},
        },
        "batch_stats": {"bn1": {"mean": rng.normal(size=4).astype(np.float32),
                                "var": np.array([1e-3, 1.0, 7e4, 2.0], np.float32)}},
    }


CONFIG = {"n_dims": 5, "strategies": ["G", "L"], "margins": [0.5, 0.5], "seed": 3, "step": 700}


def test_pack_then_load_round_trip(tmp_path):
    v = fake_variables()
    card = pretrained.pack(v, CONFIG, "tiny", tmp_path, card_fields={"command": "python -m train.main"})
    assert card["step"] == 700 and "step" not in card["config"]
    loaded, config = pretrained.load("tiny", root=tmp_path)
    # Parameters are float16 on disk (read back as float32); statistics float32 exactly, so a
    # running variance above float16's range (7e4 > 65504) survives.
    k = v["params"]["conv1"]["kernel"]
    np.testing.assert_array_equal(loaded["params"]["conv1"]["kernel"], k.astype(np.float16).astype(np.float32))
    assert loaded["params"]["conv1"]["kernel"].dtype == np.float32
    np.testing.assert_array_equal(loaded["batch_stats"]["bn1"]["var"], v["batch_stats"]["bn1"]["var"])
    assert config["step"] == 700 and config["pretrained"] == "tiny" and config["strategies"] == ["G", "L"]
    assert json.loads((tmp_path / "tiny.json").read_text())["command"] == "python -m train.main"


def shard(tmp_path, card, index=0):
    """The path of shard ``index`` a card names (``NAME.<k>.<digest>.npz``)."""
    return tmp_path / sorted(card["sha256"], key=lambda f: int(f.split(".")[1]))[index]


def test_damaged_file_is_refused_by_its_digest(tmp_path):
    card = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    blob = bytearray(shard(tmp_path, card).read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    shard(tmp_path, card).write_bytes(bytes(blob))
    with pytest.raises(pretrained.PretrainedError, match="SHA-256"):
        pretrained.load("tiny", root=tmp_path)


def test_unknown_name_and_bad_names(tmp_path):
    with pytest.raises(pretrained.PretrainedError, match="no pretrained model 'nope'"):
        pretrained.load("nope")
    with pytest.raises(pretrained.PretrainedError, match="plain name"):
        pretrained.load("../x", root=tmp_path)


def test_pack_refuses_non_finite_overflow_and_existing_files(tmp_path):
    bad = fake_variables()
    bad["params"]["conv1"]["kernel"][0, 0, 0, 0] = np.nan
    with pytest.raises(pretrained.PretrainedError, match="non-finite"):
        pretrained.pack(bad, CONFIG, "bad", tmp_path)
    with pytest.raises(pretrained.PretrainedError, match="float16"):
        pretrained.pack(fake_variables(scale=1e6), CONFIG, "big", tmp_path)
    assert list(tmp_path.iterdir()) == []  # nothing written
    card = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    before = shard(tmp_path, card).read_bytes()
    with pytest.raises(pretrained.PretrainedError, match="exists"):
        pretrained.pack(fake_variables(scale=2.0), CONFIG, "tiny", tmp_path)
    assert shard(tmp_path, card).read_bytes() == before


def test_model_spec_pretrained(tmp_path, monkeypatch):
    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    assert pretrained.available() == ("tiny",)
    info = models.load_model_spec("pretrained:tiny")
    assert info.kind == "pretrained" and info.label == "pretrained tiny"
    assert info.group_sizes == (3, 2) and info.group_names == ("G", "L")
    with pytest.raises(models.ModelSpecError, match="pretrained:nope"):
        models.load_model_spec("pretrained:nope")
    with pytest.raises(models.ModelSpecError, match="empty MODEL"):
        models.load_model_spec("pretrained:")


def test_init_from_starts_a_run_from_a_model(tmp_path, monkeypatch):
    from train import config as config_lib
    from train import step as step_lib

    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    config = config_lib.parse_args(["--init-from", "pretrained:tiny", "--n-dims", "5"])[0]
    variables = step_lib.initial_variables(config)
    np.testing.assert_array_equal(
        variables["params"]["final"]["kernel"],
        fake_variables()["params"]["final"]["kernel"].astype(np.float16).astype(np.float32),
    )
    with pytest.raises(config_lib.ConfigError, match="init-from: pretrained:tiny has 5 descriptor channels, the run 32"):
        step_lib.start_from_model("pretrained:tiny", 32)
    with pytest.raises(config_lib.ConfigError, match="init-from"):
        step_lib.start_from_model(str(tmp_path / "missing-run"), 5)


def test_large_models_are_sharded_and_read_back_whole(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "SHARD_BYTES", 200)  # conv1's kernel (216 B) gets a shard of its own
    card = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    assert sorted(f.split(".")[1] for f in card["sha256"]) == ["0", "1", "2"]
    assert all(f == f"tiny.{f.split('.')[1]}.{d[:16]}.npz" for f, d in card["sha256"].items())
    loaded, _ = pretrained.load("tiny", root=tmp_path)
    np.testing.assert_array_equal(loaded["batch_stats"]["bn1"]["var"], fake_variables()["batch_stats"]["bn1"]["var"])
    third = shard(tmp_path, card, 2)
    third.unlink()
    with pytest.raises(pretrained.PretrainedError, match=f"{third.name}: missing shard"):
        pretrained.load("tiny", root=tmp_path)


def test_packing_is_deterministic(tmp_path):
    a = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path / "a")
    b = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path / "b")
    assert a["sha256"] == b["sha256"]
    assert shard(tmp_path / "a", a).read_bytes() == shard(tmp_path / "b", b).read_bytes()


def test_the_shipped_model_loads_and_names_its_groups():
    assert "32D-GL" in pretrained.available()
    variables, config = pretrained.load("32D-GL")  # its digest is checked
    card = pretrained.card("32D-GL")
    assert card["dtype"] == {"params": "float16", "batch_stats": "float32"}
    assert card["command"].startswith("python -m train.main") and config["seed"] == 0
    info = models.load_model_spec("pretrained:32D-GL")
    assert info.n_dims == 32 and info.group_names == ("G", "L") and info.group_sizes == (16, 16)
    # Every shipped model's files together within the package budget, none of them large.
    files = [pretrained.WEIGHTS_DIR / f for name in pretrained.available()
             for f in (*pretrained.card(name)["sha256"], f"{name}.json")]
    assert sum(f.stat().st_size for f in files) <= 16 * 2**20  # the issues' bound on the shipped files
    assert max(f.stat().st_size for f in files) < 5 * 2**20  # no large file in the tree


def test_the_shipped_stereo_model_is_the_chosen_row_objective_checkpoint():
    """pretrained:32D-stereo: the 32D-GL network fine-tuned on rectified stereo with the row
    objective, the checkpoint its card's rendered-pair table names, loading like any model."""
    card = pretrained.card("32D-stereo")
    config = card["config"]
    assert config["data"] == "stereo" and config["row_weight"] > 0 and config["init_from"] == "pretrained:32D-GL"
    choice = card["heldout"]["rendered_choice"]
    steps = {k: v for k, v in choice["checkpoints"].items() if k.isdigit()}
    best = min(steps, key=lambda k: steps[k]["SGM + refinement, cost sand"]["bad_2"])
    assert int(best) == choice["chosen"] == card["step"]
    assert set(steps) == {str(s) for s in card["selection"]["saved_steps"]}
    info = models.load_model_spec("pretrained:32D-stereo")  # its digest is checked
    assert info.group_names == ("G", "L") and info.group_sizes == (16, 16)


# ------------------------------------------------------------- issue 36: cards, shards, packing


def _rewrite_card(tmp_path, name="tiny", **changes):
    path = tmp_path / f"{name}.json"
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))
    return data


@pytest.mark.parametrize("text, message", [
    ('["sha256", "config", "step"]', "must be a JSON object, not a list"),  # A6
    ('"the keys sha256, config and step"', "must be a JSON object, not a str"),  # A7
    ('{"sha256": ["tiny.npz"], "config": {}, "step": 1}', "'sha256' must map each shard"),
    ('{"sha256": {"tiny.npz": "00"}, "config": {}, "step": 1}', "64 lowercase hex"),
    ('{"sha256": {"tiny.npz": "' + "0" * 64 + '"}, "config": "n_dims 5", "step": 1}', "'config' must be a JSON object"),
    ('{"sha256": {"tiny.npz": "' + "0" * 64 + '"}, "config": {}, "step": "abc"}', "'step' must be a non-negative integer"),  # A9
    ('{"sha256": {"tiny.npz": "' + "0" * 64 + '"}, "config": {"strategies": "GL"}, "step": 1}', "list of names"),
])
def test_a_card_of_the_wrong_shape_is_one_line_naming_the_field(text, message, tmp_path):
    """A6, A7, A9: a card that parses as JSON but is a list, a string containing the key names,
    or an object whose fields have the wrong types is a PretrainedError naming the card and
    the field (not a TypeError or a bare ValueError from int())."""
    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    (tmp_path / "tiny.json").write_text(text)
    with pytest.raises(pretrained.PretrainedError, match=message) as caught:
        pretrained.load("tiny", root=tmp_path)
    assert str(tmp_path / "tiny.json") in str(caught.value) and "\n" not in str(caught.value)


def test_shard_names_are_confined_to_the_model_folder(tmp_path):
    """A10: a card naming ../outside.npz (with its right digest), another model's shard or a
    link out of the folder is refused before the file is read."""
    models_dir = tmp_path / "models"
    card = pretrained.pack(fake_variables(), CONFIG, "tiny", models_dir)
    first = shard(models_dir, card)
    outside = tmp_path / "outside.npz"
    outside.write_bytes(first.read_bytes())
    digest = card["sha256"][first.name]
    for named in ("../outside.npz", "other.0." + digest[:16] + ".npz", "sub/tiny.npz"):
        _rewrite_card(models_dir, sha256={named: digest})
        with pytest.raises(pretrained.PretrainedError, match="is not a shard name of 'tiny'"):
            pretrained.load("tiny", root=models_dir)
    link = models_dir / "tiny.npz"
    link.symlink_to(outside)
    _rewrite_card(models_dir, sha256={"tiny.npz": digest})
    with pytest.raises(pretrained.PretrainedError, match="leads out of"):
        pretrained.load("tiny", root=models_dir)


def test_a_card_listing_some_shards_only_is_refused(tmp_path, monkeypatch):
    """A11: a card whose digests are right but that lists only some shards loads a partial
    tree today; the tree is checked against the card's leaves (and, for a card without
    leaves, against the network's own: the shipped model with only shard 0 listed)."""
    monkeypatch.setattr(pretrained, "SHARD_BYTES", 200)
    card = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    first = shard(tmp_path, card)
    _rewrite_card(tmp_path, sha256={first.name: card["sha256"][first.name]})
    with pytest.raises(pretrained.PretrainedError, match=r"lack \d+ of its 5 arrays"):
        pretrained.load("tiny", root=tmp_path)
    # The shipped card without its 'leaves' and with only its first shard, as A11 was found.
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    meta = pretrained.card("32D-GL")
    for file in meta["sha256"]:
        (shipped / file).write_bytes((pretrained.WEIGHTS_DIR / file).read_bytes())
    meta.pop("leaves")
    (shipped / "32D-GL.json").write_text(json.dumps(meta))
    pretrained.load("32D-GL", root=shipped)  # all shards: the network's leaves, loads
    first_shipped = sorted(meta["sha256"])[0]  # the shard holding the first arrays
    meta["sha256"] = {first_shipped: meta["sha256"][first_shipped]}
    (shipped / "32D-GL.json").write_text(json.dumps(meta))
    with pytest.raises(pretrained.PretrainedError,
                       match=rf"32D-GL.json: the shards it lists \({re.escape(first_shipped)}\) lack"):
        pretrained.load("32D-GL", root=shipped)


def test_pack_refuses_an_out_dir_that_cannot_be_a_folder(tmp_path):
    """A21: an out_dir that is a file, or under a file, is one PretrainedError before anything
    is written (was a FileExistsError)."""
    blocker = tmp_path / "file"
    blocker.write_text("mine")
    for out in (blocker, blocker / "sub"):
        with pytest.raises(pretrained.PretrainedError, match="not a folder|is a file"):
            pretrained.pack(fake_variables(), CONFIG, "tiny", out)
    assert blocker.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_failed_repack_leaves_the_old_model_loading(tmp_path, monkeypatch):
    """A22, A23: overwrite=True used to replace the shards first, so a card write that failed
    (the card path a folder, a full disk) left a model failing its SHA-256 check. Now a card
    path that is a folder is refused before any write, and a disk that fills up at any write
    leaves the old card and shards as they were (and no new file behind)."""
    old = fake_variables()
    pretrained.pack(old, CONFIG, "tiny", tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    card_dir = tmp_path / "blocked"
    card_dir.mkdir()
    (card_dir / "tiny.json").mkdir()  # A22
    with pytest.raises(pretrained.PretrainedError, match="tiny.json: a folder"):
        pretrained.pack(old, CONFIG, "tiny", card_dir, overwrite=True)
    assert [p.name for p in card_dir.iterdir()] == ["tiny.json"]  # no shard written first

    real_write = pretrained.write_bytes_atomic
    for fail_at in (0, 1):  # A23: the first new shard, then the card (the last write)
        writes = []

        def full_disk(path, data, fail_at=fail_at, writes=writes):
            writes.append(path)
            if len(writes) - 1 == fail_at or (fail_at == 1 and str(path).endswith(".json")):
                raise OSError(28, "No space left on device", str(path))
            real_write(path, data)

        monkeypatch.setattr(pretrained, "write_bytes_atomic", full_disk)
        with pytest.raises(pretrained.PretrainedError, match="No space left on device.*unchanged"):
            pretrained.pack(fake_variables(scale=2.0), CONFIG, "tiny", tmp_path, overwrite=True)
        monkeypatch.setattr(pretrained, "write_bytes_atomic", real_write)
        after = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
        assert after == before, fail_at
        loaded, _ = pretrained.load("tiny", root=tmp_path)  # its SHA-256 checks pass
        np.testing.assert_array_equal(loaded["params"]["conv1"]["kernel"],
                                      old["params"]["conv1"]["kernel"].astype(np.float16).astype(np.float32))
    # A repack that succeeds replaces the set: the new card's shards only, no stale file.
    new = pretrained.pack(fake_variables(scale=2.0), CONFIG, "tiny", tmp_path, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == sorted([*new["sha256"], "tiny.json"])


# --------------------------------------------------------------- python -m train.pretrained


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A saved 4-channel SAND run (step 0) with a validation score in its metrics and the
    config.json train.main writes: everything train.pretrained needs to pack it."""
    import tiny_runs

    run = tiny_runs.save_tiny_sand_run(tmp_path_factory.mktemp("pack") / "run")
    (run / "metrics.jsonl").write_text(json.dumps(
        {"step": 0, "heldout": {"train": {"global_auc": 90.0, "local_auc": 80.0}}}) + "\n")
    (run / "config.json").write_text(json.dumps({"kind": "sand", "n_dims": 4}))
    return run


def _pack_cli(argv, capsys):
    from train import pretrained as pretrained_cli

    code = pretrained_cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


def test_pack_cli_refuses_bad_names_existing_models_and_blocked_outs_in_one_line(tiny_run, tmp_path, capsys):
    """AP1, AP3, AP4: --name ../x, packing again without --overwrite and an --out that is a
    file are one 'python -m train.pretrained: error:' line and exit 2 (were tracebacks, exit
    1), before the checkpoint is loaded; nothing is written or replaced."""
    out = tmp_path / "models"
    pretrained.pack(fake_variables(), CONFIG, "tiny", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    blocker = tmp_path / "a-file"
    blocker.write_text("mine")
    for argv, message in (
        ([tiny_run, "--name", "../x", "--out", out], "'../x' is not a plain name"),  # AP1
        ([tiny_run, "--name", "tiny", "--out", out], "tiny.json exists (pass overwrite=True"),  # AP3
        ([tiny_run, "--name", "tiny", "--out", blocker], "a-file: exists and is not a folder"),  # AP4
        ([tiny_run, "--name", "tiny", "--out", blocker / "sub"], "is a file"),
        ([tmp_path / "missing", "--name", "new", "--out", out], "no such run directory"),
        ([tiny_run, "--name", "new", "--out", out, "--scores", tmp_path / "none.json"], "--scores"),
        ([tiny_run, "--name", "new", "--out", out, "--version", "0"], "--version must be >= 1, got 0"),
    ):
        code, err = _pack_cli(argv, capsys)
        assert code == 2 and err.startswith("python -m train.pretrained: error: ") and message in err, err
        assert len(err.strip().splitlines()) == 1, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before and blocker.read_text() == "mine"


def test_pack_cli_refuses_a_run_of_another_trainer(tiny_run, tmp_path, capsys):
    """AP6: a train.disparity (or train.posenet) run, told by its config.json's kind or by its
    checkpoint's, is refused in one line, exit 2, nothing packed (was packed as a SAND model
    whose card command train.main refuses, exit 0)."""
    import shutil

    from sand_jax import checkpoint

    other = tmp_path / "disparity-run"
    shutil.copytree(tiny_run, other)
    (other / "config.json").write_text(json.dumps({"kind": "disparity", "task": "disparity"}))
    code, err = _pack_cli([other, "--name", "x", "--out", tmp_path / "out"], capsys)
    assert code == 2 and "a disparity or segmentation head run (kind 'disparity'), not a SAND network run" in err, err
    # No config.json: the checkpoint's own kind.
    variables, _ = checkpoint.load(tiny_run)
    bare = tmp_path / "bare"
    checkpoint.save(bare, variables, {"n_dims": 4, "kind": "posenet"}, 0)
    (bare / "metrics.jsonl").write_text((tiny_run / "metrics.jsonl").read_text())
    code, err = _pack_cli([bare, "--name", "x", "--out", tmp_path / "out"], capsys)
    assert code == 2 and "a PoseNet run (kind 'posenet'), not a SAND network run" in err, err
    assert not (tmp_path / "out").exists()


def test_pack_cli_writes_the_release_number_and_notes_on_the_card(tiny_run, tmp_path, capsys):
    out = tmp_path / "models"
    code, err = _pack_cli([tiny_run, "--name", "tiny", "--out", out, "--version", "3", "--note", "a line"], capsys)
    assert code == 0, err
    card = json.loads((out / "tiny.json").read_text())
    assert card["version"] == 3 and card["notes"] == ["a line"] and card["step"] == 0
    pretrained.load("tiny", root=out)  # the extra fields leave the card loadable
