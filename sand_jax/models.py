"""MODEL arguments: one string that names a network, resolved to its variables.

The evaluation scripts, ``python -m sand_jax export`` and ``python -m sand_jax describe`` all
take the same MODEL strings:

* a training run directory (its latest checkpoint), its ``checkpoints/`` folder or one step
  folder ``RUN/checkpoints/<step>`` (Orbax, written by ``python -m train.main``);
* a published PyTorch checkpoint file (``.pth``/``.pt``; needs ``torch``);
* ``random:N``: the network with random weights and N descriptor channels (``random:N:SEED``
  for another seed), the "random-init" baseline;
* ``init:RUN``: the step-0 network of the training run ``RUN``, rebuilt from its config and
  seed exactly as ``train.main`` initialised it (:mod:`sand_jax.evaluation.protocol`);
* ``pretrained:NAME``: a model shipped inside the package (:mod:`sand_jax.pretrained`, e.g.
  ``pretrained:32D-GL``), its SHA-256 checked on load.

:func:`load_model_spec` returns the variables and a :class:`ModelInfo` (config, channel groups,
a default label). Problems with the string itself raise :class:`ModelSpecError`; problems
with the files it names raise :class:`sand_jax.checkpoint.CheckpointError`. Both carry a
one-line message naming the argument.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax

from sand_jax import checkpoint, pretrained
from sand_jax.evaluation import protocol
from sand_jax._api import init, n_dims_of

__all__ = ["ModelInfo", "ModelSpecError", "load_model_spec", "random_variables", "MODEL_HELP"]

MODEL_HELP = "run directory, checkpoint step folder, .pt/.pth file, random:N, init:RUN or pretrained:NAME"


class ModelSpecError(ValueError):
    """A MODEL string that names no network (the message is one line and names it)."""


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """What a MODEL string resolved to.

    Attributes:
      kind: ``'run'`` (an Orbax checkpoint), ``'torch'`` (a published file), ``'random'``,
        ``'init'`` or ``'pretrained'`` (shipped in the package).
      spec: the string.
      label: a default row label (the run and step, the file's stem, ``random-init ND``, ...).
      config: the checkpoint's config (for random weights and PyTorch files only ``n_dims``
        and, for a file, ``source``; for ``init:RUN`` the run's config with ``step`` 0).
      group_sizes: channels per mining strategy (one group unless the config says otherwise).
      group_names: the strategies' names, e.g. ``('G', 'L')``; empty for one unnamed group.
    """

    kind: str
    spec: str
    label: str
    config: dict[str, Any]
    group_sizes: tuple[int, ...]
    group_names: tuple[str, ...]

    @property
    def n_dims(self) -> int:
        return sum(self.group_sizes)


@functools.lru_cache(maxsize=None)
def random_variables(n_dims: int, seed: int = 0) -> dict[str, Any]:
    """Random-init variables (cached: initialising compiles the network once per n_dims)."""
    return init(jax.random.key(seed), n_dims)


def load_model_spec(spec: str) -> tuple[dict[str, Any], ModelInfo]:
    """Resolves one MODEL string (module docstring) to ``(variables, info)``.

    Raises:
      ModelSpecError: an empty string, a malformed ``random:`` spec, a path that does not
        exist, an ``init:`` run whose config cannot be rebuilt.
      sand_jax.checkpoint.CheckpointError: a path that is not a readable checkpoint.
    """
    if not spec.strip() or spec.strip() in ("init:", "random:", "pretrained:"):
        # An empty path would silently mean the current directory.
        raise ModelSpecError(f"{spec!r}: empty MODEL (expected a {MODEL_HELP})")
    if spec.startswith("random:"):
        parts = spec.split(":")
        try:
            n_dims = int(parts[1])
            seed = int(parts[2]) if len(parts) > 2 else 0
            if n_dims < 1 or len(parts) > 3:
                raise ValueError
        except (ValueError, IndexError):
            raise ModelSpecError(f"{spec!r}: expected random:N or random:N:SEED with N >= 1") from None
        variables = random_variables(n_dims, seed)
        return variables, ModelInfo("random", spec, f"random-init {n_dims}D", {"n_dims": n_dims}, (n_dims,), ())
    if spec.startswith("init:"):
        return _initial_model(spec)
    if spec.startswith("pretrained:"):
        name = spec[len("pretrained:"):]
        try:
            variables, config = pretrained.load(name)
        except pretrained.PretrainedError as e:
            raise ModelSpecError(f"{spec}: {e}") from None
        n_dims = n_dims_of(variables)
        sizes, names = protocol.channel_groups(config, n_dims)
        return variables, ModelInfo("pretrained", spec, f"pretrained {name}", config, sizes, names)
    path = Path(spec)
    if not path.exists():
        raise ModelSpecError(f"{spec}: no such run directory, checkpoint or file")
    if path.is_file():
        variables = checkpoint.load_torch(path)
        n_dims = n_dims_of(variables)
        config = {"n_dims": n_dims, "source": str(path)}
        return variables, ModelInfo("torch", spec, path.stem, config, (n_dims,), ())
    variables, config = checkpoint.load(path)
    n_dims = n_dims_of(variables)
    sizes, names = protocol.channel_groups(config, n_dims)
    run = path.absolute()
    label = (
        f"{run.parent.parent.name}@{run.name}"
        if run.parent.name == checkpoint.CHECKPOINT_SUBDIR
        else run.name
    )
    return variables, ModelInfo("run", spec, label, config, sizes, names)


def _initial_model(spec: str) -> tuple[dict[str, Any], ModelInfo]:
    """``init:RUN``: the run's step-0 variables, from the config of its latest checkpoint."""
    run = Path(spec[len("init:"):])
    if not run.exists():
        raise ModelSpecError(f"{spec}: no such run directory {run}")
    _, stored = checkpoint.load(run)
    try:
        n_dims, seed = int(stored["n_dims"]), int(stored["seed"])
        scale = float(stored.get("descriptor_init_scale", 1.0))
        if n_dims < 1 or not scale > 0:
            raise ValueError(f"n_dims {n_dims}, descriptor_init_scale {scale}")
    except (KeyError, ValueError, TypeError) as e:
        raise ModelSpecError(f"{spec}: the run's config cannot be rebuilt ({type(e).__name__}: {e})") from None
    try:
        init_key, _ = protocol.run_keys(seed)
    except ValueError as e:
        raise ModelSpecError(f"{spec}: the run's config cannot be rebuilt ({e})") from None
    start = stored.get("init_from") or ""
    if start:  # a run fine-tuned from another network starts from that network
        if start.startswith("init:") or Path(start).absolute() == run.absolute():
            raise ModelSpecError(f"{spec}: the run starts from {start!r}, which cannot be rebuilt here")
        variables, _ = load_model_spec(start)
    else:
        variables = protocol.initial_variables(init_key, n_dims, descriptor_init_scale=scale)
    sizes, names = protocol.channel_groups(stored, n_dims)
    config_row = {**stored, "step": 0}  # the network before its first update
    label = f"init of {run.absolute().name}"
    return variables, ModelInfo("init", spec, label, config_row, sizes, names)
