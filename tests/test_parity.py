"""Parity of the Flax branch with an independent PyTorch twin of the published network.

The twin (``tests/torch_twin.py``) is transcribed from the authors' published network,
independently of ``sand_jax/nn/network.py``; with random weights and random BN statistics, saved
in the published checkpoint format and read back through
:func:`sand_jax.checkpoint.load_torch`, both must agree to float precision in inference and in
training mode (outputs and updated running statistics).
"""

from __future__ import annotations

import pickle

import chex
import numpy as np
import pytest
from flax import traverse_util

torch = pytest.importorskip("torch")

import jax  # noqa: E402

import sand_jax  # noqa: E402
from sand_jax.checkpoint import CheckpointError, load_torch, torch_key_map  # noqa: E402

import torch_twin  # noqa: E402  (pytest's default import mode puts tests/ on sys.path)

RTOL = 1e-4  # max|a - b| <= RTOL * max|b|
SMALL = (37, 53)  # under 153 px: the published net fails here, the port pools whole axes
LARGE = (161, 197)  # every pooling window fits the 1/4-scale map (66 x 75)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # the CPU is shared; keep the twin from oversubscribing it
    yield
    torch.set_num_threads(old)


def _images(batch, hw, seed=0):
    return np.random.default_rng(seed).random((batch, *hw, 3), dtype=np.float32)


def _close(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, f"{what}: shapes {a.shape} vs {b.shape}"
    err = float(np.max(np.abs(a - b)))
    scale = float(np.max(np.abs(b)))
    assert err <= RTOL * scale, f"{what}: max|jax - torch| = {err:.3g}, max|torch| = {scale:.3g}"
    return err, scale


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """n_dims -> (eval-mode twin with whole-axis pooling fallback, Flax variables per prefix)."""
    out = {}
    root = tmp_path_factory.mktemp("parity")
    for n_dims, seed in ((32, 1), (3, 2)):
        model = torch_twin.make(n_dims, seed=seed, pool_fallback=True)
        loaded = {}
        for prefix in ("branch.", ""):
            path = root / f"sand{n_dims}_{prefix or 'bare'}.pt"
            torch_twin.save_published(model, path, prefix=prefix)
            loaded[prefix] = load_torch(path)
        out[n_dims] = (model, loaded)
    return out


def _torch_eval(model, x, *, fallback=True):
    model.pool_fallback = fallback
    try:
        with torch.inference_mode():
            return torch_twin.to_nhwc(model.eval()(torch_twin.to_nchw(x)))
    finally:
        model.pool_fallback = True


def test_twin_has_the_published_keys():
    model = torch_twin.make(32, seed=None)
    keys = {k for k in model.state_dict() if not k.endswith("num_batches_tracked")}
    assert keys == {row[0] for row in torch_key_map()}
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(3.34e6, rel=0.01)


def test_prefixes_load_the_same_variables(twins):
    for n_dims, (_, loaded) in twins.items():
        chex.assert_trees_all_equal(loaded["branch."], loaded[""])  # structure, shapes, values
        assert sand_jax.n_dims_of(loaded[""]) == n_dims


@pytest.mark.parametrize(
    ("n_dims", "hw"),
    [(32, LARGE), (32, SMALL), (3, SMALL)],
    ids=["32D-161x197", "32D-37x53", "3D-37x53"],
)
def test_inference_parity(twins, n_dims, hw):
    model, loaded = twins[n_dims]
    x = _images(1, hw, seed=n_dims)
    if hw == LARGE:
        # Every window fits: the published network itself (no fallback) is the reference.
        ref = _torch_eval(model, x, fallback=False)
    else:
        with pytest.raises(RuntimeError):
            _torch_eval(model, x, fallback=False)  # the published network fails under 153 px
        ref = _torch_eval(model, x, fallback=True)  # the port's documented whole-axis pooling
    for prefix in ("branch.", ""):
        out = sand_jax.features(loaded[prefix], x)
        assert out.shape == (1, *hw, n_dims) and out.dtype == np.float32
        _close(out, ref, f"n_dims={n_dims} {hw} prefix={prefix!r}")


def test_inference_parity_batch_and_unbatched(twins):
    model, loaded = twins[32]
    x = _images(2, SMALL, seed=5)
    ref = _torch_eval(model, x)
    _close(sand_jax.features(loaded["branch."], x), ref, "batch of 2")
    _close(sand_jax.features(loaded["branch."], x[1]), ref[1], "unbatched")


def _bn_buffers(model):
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()
            if k.endswith(("running_mean", "running_var"))}


def test_train_mode_parity(tmp_path, hw=SMALL):
    """One training-mode forward: same outputs, same updated running mean / var.

    PyTorch updates the running variance with the *unbiased* batch variance (momentum 0.1);
    at 37x53 the 32- and 64-px pyramid branches see one pooled cell per image, so with a
    batch of 2 the correction is a factor 2 there and the comparison is sharp. (One size only,
    as a training-mode compile is slow; the pooling of the published network at larger sizes
    is covered by the inference tests.)
    """
    model = torch_twin.make(32, seed=7, pool_fallback=True)
    path = tmp_path / "sand.pt"
    torch_twin.save_published(model, path)
    variables = load_torch(path)
    before = _bn_buffers(model)
    x = _images(2, hw, seed=11)

    model.train()
    with torch.no_grad():
        ref = torch_twin.to_nhwc(model(torch_twin.to_nchw(x)))
    after = _bn_buffers(model)
    dense, new_stats = sand_jax.apply_train(variables, jax.numpy.asarray(x))
    _close(dense, ref, f"train-mode output {hw}")

    # The twin's updated buffers as a batch_stats tree, by the checkpoint's key map.
    rows = [(key, fpath) for key, collection, fpath, _ in torch_key_map() if collection == "batch_stats"]
    expected = traverse_util.unflatten_dict({fpath: after[key] for key, fpath in rows})
    # Each leaf to RTOL of its own largest magnitude, as _close: both trees divided by it.
    scales = jax.tree.map(lambda b: max(float(np.max(np.abs(b))), 1e-30), expected)
    chex.assert_trees_all_close(
        jax.tree.map(np.divide, new_stats, scales), jax.tree.map(np.divide, expected, scales),
        rtol=0.0, atol=RTOL,
    )
    changed = sum(not np.allclose(after[key], before[key]) for key, _ in rows)
    assert changed > 100  # the buffers really moved (the comparison is not vacuous)


# ---------------------------------------------------------------------------------------------
# load_torch error paths


@pytest.fixture(scope="module")
def state_dict():
    return torch_twin.published_state_dict(torch_twin.make(10, seed=3), prefix="branch.")


def _save(path, sd):
    torch.save({"model": sd}, str(path))
    return path


def test_missing_key_is_named(tmp_path, state_dict):
    sd = dict(state_dict)
    del sd["branch.layer3.1.conv2.1.running_var"]
    with pytest.raises(CheckpointError, match=r"missing.*layer3\.1\.conv2\.1\.running_var"):
        load_torch(_save(tmp_path / "missing.pt", sd))


def test_unexpected_key_is_named(tmp_path, state_dict):
    sd = dict(state_dict)
    sd["branch.layer5.0.conv1.0.0.weight"] = torch.zeros(3, 3, 3, 3)
    with pytest.raises(CheckpointError, match=r"unexpected.*layer5\.0\.conv1\.0\.0\.weight"):
        load_torch(_save(tmp_path / "unexpected.pt", sd))


def test_shape_mismatch_names_key_and_shapes(tmp_path, state_dict):
    sd = dict(state_dict)
    sd["branch.lastconv.2.weight"] = torch.zeros(32, 64, 1, 1)
    with pytest.raises(CheckpointError) as info:
        load_torch(_save(tmp_path / "shape.pt", sd))
    msg = str(info.value)
    assert "lastconv.2.weight" in msg and "(32, 64, 1, 1)" in msg and "(32, 128, 1, 1)" in msg

    sd = dict(state_dict)
    sd["branch.layer1.0.conv2.1.bias"] = torch.zeros(31)
    with pytest.raises(CheckpointError, match=r"layer1\.0\.conv2\.1\.bias.*\(31,\).*\(32,\)"):
        load_torch(_save(tmp_path / "shape_vec.pt", sd))


def test_not_a_checkpoint_names_the_file(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("this is not a checkpoint\n")
    with pytest.raises(CheckpointError, match="notes.txt"):
        load_torch(path)
    with pytest.raises(CheckpointError, match="nowhere.pt"):
        load_torch(tmp_path / "nowhere.pt")
    path = tmp_path / "list.pt"
    torch.save([1, 2, 3], str(path))
    with pytest.raises(CheckpointError, match="list.pt"):
        load_torch(path)


class _Payload:
    """Unpickling this creates the file ``marker`` (a stand-in for arbitrary code)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_load_torch_does_not_execute_pickled_code(tmp_path):
    # The payload is live: unpickling it unsafely creates its marker.
    control = tmp_path / "control_marker"
    pickle.loads(pickle.dumps(_Payload(control))).close()
    assert control.exists()

    for name, write in (
        ("zip.pt", lambda p, obj: torch.save(obj, str(p))),  # torch's zip format
        ("legacy.pt", lambda p, obj: p.write_bytes(pickle.dumps(obj, protocol=2))),  # a bare pickle
    ):
        marker = tmp_path / f"marker_{name}"
        path = tmp_path / name
        write(path, {"model": {"final.weight": _Payload(marker)}})
        with pytest.raises(CheckpointError, match=name):
            load_torch(path)
        assert not marker.exists(), f"loading {name} executed code from the file"
