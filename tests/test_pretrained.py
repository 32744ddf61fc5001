"""Shipped weights (sand_jax.pretrained): packing, loading, digests, the pretrained:NAME spec."""

import json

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


def test_damaged_file_is_refused_by_its_digest(tmp_path):
    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    blob = bytearray((tmp_path / "tiny.npz").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tmp_path / "tiny.npz").write_bytes(bytes(blob))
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
    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    before = (tmp_path / "tiny.npz").read_bytes()
    with pytest.raises(pretrained.PretrainedError, match="exists"):
        pretrained.pack(fake_variables(scale=2.0), CONFIG, "tiny", tmp_path)
    assert (tmp_path / "tiny.npz").read_bytes() == before


def test_model_spec_pretrained(tmp_path, monkeypatch):
    pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path)
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    assert pretrained.available() == ("tiny",)
    variables, info = models.load_model_spec("pretrained:tiny")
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
    assert sorted(card["sha256"]) == ["tiny.1.npz", "tiny.2.npz", "tiny.npz"]
    loaded, _ = pretrained.load("tiny", root=tmp_path)
    np.testing.assert_array_equal(loaded["batch_stats"]["bn1"]["var"], fake_variables()["batch_stats"]["bn1"]["var"])
    (tmp_path / "tiny.2.npz").unlink()
    with pytest.raises(pretrained.PretrainedError, match="tiny.2.npz: missing shard"):
        pretrained.load("tiny", root=tmp_path)


def test_packing_is_deterministic(tmp_path):
    a = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path / "a")
    b = pretrained.pack(fake_variables(), CONFIG, "tiny", tmp_path / "b")
    assert a["sha256"] == b["sha256"]
    assert (tmp_path / "a" / "tiny.npz").read_bytes() == (tmp_path / "b" / "tiny.npz").read_bytes()


def test_the_shipped_model_loads_and_names_its_groups():
    assert "32D-GL" in pretrained.available()
    variables, config = pretrained.load("32D-GL")  # its digest is checked
    card = pretrained.card("32D-GL")
    assert card["dtype"] == {"params": "float16", "batch_stats": "float32"}
    assert card["command"].startswith("python -m train.main") and config["seed"] == 0
    _, info = models.load_model_spec("pretrained:32D-GL")
    assert info.n_dims == 32 and info.group_names == ("G", "L") and info.group_sizes == (16, 16)
    files = [pretrained.WEIGHTS_DIR / f for f in (*card["sha256"], "32D-GL.json")]
    assert sum(f.stat().st_size for f in files) <= 16 * 2**20  # the bound on the shipped files
    assert max(f.stat().st_size for f in files) < 5 * 2**20  # no large file in the tree
