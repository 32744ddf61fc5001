"""MODEL arguments: one string that names a network, resolved to its variables.

The evaluation scripts, ``python -m sand_jax export`` and ``python -m sand_jax describe`` all
take the same MODEL strings:

* a training run directory (its latest checkpoint), its ``checkpoints/`` folder or one step
  folder ``RUN/checkpoints/<step>`` (Orbax, written by ``python -m train.main``);
* a published PyTorch checkpoint file (``.pth``/``.pt``; needs ``torch``);
* ``random:N``: the network with random weights and N descriptor channels (``random:N:SEED``
  for another seed), the "random-init" baseline;
* ``init:RUN``: the step-0 network of the training run ``RUN``, rebuilt from its config and
  seed exactly as ``train.main`` initialised it (:func:`run_keys`, :func:`initial_variables`);
* ``pretrained:NAME``: a model shipped inside the package (:mod:`sand_jax.pretrained`, e.g.
  ``pretrained:32D-GL``), its SHA-256 checked on load.

:func:`load_model_spec` returns a :class:`Model`: the variables with what their run trained
them as (config, channel groups, normalisation, a default label), and the one dense function
every consumer computes descriptors with (:meth:`Model.dense`, :func:`dense`,
:func:`jitted_dense`). Problems with the string itself raise :class:`ModelSpecError`; problems
with the files it names raise :class:`sand_jax.checkpoint.CheckpointError`. Both carry a
one-line message naming the argument.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
from pathlib import Path
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from sand_jax import checkpoint, pretrained
from sand_jax import strategies as strategies_lib
from sand_jax._api import features, init, n_dims_of, normalize_groups, with_input_standardization
from sand_jax.nn.network import DEFAULT_PADDING

__all__ = ["Model", "ModelSpecError", "absolute_spec", "channel_groups", "check_spec", "dense", "initial_variables",
           "jitted_dense", "load_model_spec", "random_variables", "run_keys", "split_label", "MODEL_HELP",
           "MAX_RANDOM_DIMS", "SEED_LIMIT"]

MAX_RANDOM_DIMS = 4096  # random:N's N: a 512 x 512 dense map of 4096 channels already holds 4 GiB
SEED_LIMIT = 2**32  # random:N:SEED's SEED: jax.random.key wraps larger seeds (repeating another's)
MODEL_HELP = (f"run directory, checkpoint step folder, .pt/.pth file, random:N[:SEED] (N 1..{MAX_RANDOM_DIMS}, "
              "SEED 0..2**32-1), init:RUN or pretrained:NAME")
# The grammar's prefixes that name no file (everything else is a path, or init: and a path).
_NOT_PATHS = ("random:", "pretrained:")
_RANDOM = re.compile(r"random:([0-9]+)(?::([0-9]+))?", re.ASCII)


class ModelSpecError(ValueError):
    """A MODEL string that names no network (the message is one line and names it)."""


def dense(
    variables: Any,
    images: Any,
    *,
    group_sizes: Sequence[int],
    l2_normalize: bool,
    padding: int = DEFAULT_PADDING,
    tile: tuple[int, int] | None = None,
) -> jax.Array:
    """Descriptors as a run's loss saw them: :func:`sand_jax.features` (with ``tile``, tile by
    tile in bounded memory), each channel group then
    normalised to unit length when the run trained with ``l2_normalize``.

    Args:
      variables: the network's variables.
      images: float ``(H, W, 3)`` or ``(N, H, W, 3)`` in [0, 1].
      group_sizes: channels per descriptor group (summing to the network's channels).
      l2_normalize: whether each group is normalised.
      padding, tile: as :func:`sand_jax.features`.

    Returns:
      ``(H, W, C)`` or ``(N, H, W, C)``. Traceable (inside ``jax.jit``) when ``tile`` is None.
    """
    d = features(variables, images, padding=padding, tile=tile)
    return normalize_groups(d, tuple(int(n) for n in group_sizes)) if l2_normalize else d


def jitted_dense(
    group_sizes: Sequence[int], l2_normalize: bool, compiler_options: tuple[tuple[str, Any], ...] = ()
) -> Callable[[Any, jax.Array], jax.Array]:
    """:func:`dense` compiled as ``(variables, images (N, H, W, 3)) -> (N, H, W, C)``, one
    function per ``(group_sizes, l2_normalize, compiler_options)`` (shared by every caller), for
    loops that call it with changing variables (a branch being fine-tuned)."""
    return _jitted_dense(tuple(int(n) for n in group_sizes), bool(l2_normalize), tuple(compiler_options))


@functools.lru_cache(maxsize=8)
def _jitted_dense(group_sizes: tuple[int, ...], l2_normalize: bool, compiler_options: tuple[tuple[str, Any], ...]):
    return jax.jit(functools.partial(dense, group_sizes=group_sizes, l2_normalize=l2_normalize),
                   compiler_options=dict(compiler_options) or None)


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A loaded network: its variables with what its run trained it as.

    Attributes:
      variables: Flax variables ``{'params', 'batch_stats'}``.
      kind: ``'run'`` (an Orbax checkpoint), ``'torch'`` (a published file), ``'random'``,
        ``'init'``, ``'pretrained'`` (shipped in the package) or ``'variables'``
        (:meth:`from_variables`).
      spec: the MODEL string it came from (``''`` for :meth:`from_variables`).
      label: a row label (the run and step, the file's stem, ``random-init ND``, ...).
      config: the checkpoint's config (for random weights and PyTorch files only ``n_dims``
        and, for a file, ``source``; for ``init:RUN`` the run's config with ``step`` 0).
      group_sizes: channels per mining strategy (one group unless the config says otherwise).
      group_names: the strategies' names, e.g. ``('G', 'L')``; empty for one unnamed group.
    """

    variables: Any
    kind: str
    spec: str
    label: str
    config: Mapping[str, Any]
    group_sizes: tuple[int, ...]
    group_names: tuple[str, ...] = ()

    @classmethod
    def from_variables(
        cls, variables: Any, *, group_sizes: Sequence[int] | None = None, l2_normalize: bool = False,
        label: str = "", config: Mapping[str, Any] | None = None,
    ) -> "Model":
        """A :class:`Model` of variables in hand (one group of every channel unless
        ``group_sizes`` says otherwise; ``config`` adds to ``{'n_dims', 'l2_normalize'}``).

        Raises:
          ValueError: ``group_sizes`` that are not positive or do not sum to the channels.
        """
        n_dims = n_dims_of(variables)
        sizes = (n_dims,) if not group_sizes else tuple(int(n) for n in group_sizes)
        if sum(sizes) != n_dims or min(sizes) < 1:
            raise ValueError(f"group_sizes {sizes} must be positive and sum to the network's {n_dims} channels")
        stored = {**(config or {}), "n_dims": n_dims, "l2_normalize": bool(l2_normalize)}
        return cls(variables, "variables", "", label or f"{n_dims}D network", stored, sizes)

    @classmethod
    def of_head_run(cls, variables: Any, config: Mapping[str, Any], path: str | os.PathLike) -> "Model":
        """The SAND branch stored in a fine-tuning run's checkpoint (``train.disparity``,
        ``train.posenet``): ``config`` is the run's, whose ``group_sizes`` and ``l2_normalize``
        say how the head saw the branch's features; labelled by the folder's name."""
        sizes = tuple(int(n) for n in config.get("group_sizes") or (n_dims_of(variables),))
        return cls(variables, "run", str(path), Path(path).absolute().name, config, sizes)

    @property
    def n_dims(self) -> int:
        return sum(self.group_sizes)

    @property
    def l2_normalize(self) -> bool:
        """Whether each group is normalised to unit length (as the run trained it)."""
        return bool(self.config.get("l2_normalize"))

    @property
    def mining(self) -> str:
        """The strategies joined (``'G+L'``), ``'-'`` for one unnamed group."""
        return "+".join(self.group_names) if self.group_names else "-"

    @property
    def description(self) -> str:
        """One line for a log: what the network is and where it came from."""
        groups = "+".join(self.group_names) or str(self.n_dims)
        if self.kind == "run":
            return f"run {self.spec} step {self.config.get('step')} ({groups})"
        if self.kind == "random":
            return f"random {self.n_dims}D SAND network"
        return f"{self.kind} model {self.spec or self.label} ({self.label})"

    def with_label(self, label: str) -> "Model":
        return dataclasses.replace(self, label=label)

    def dense(self, images: Any, *, padding: int = DEFAULT_PADDING, tile: tuple[int, int] | None = None) -> np.ndarray:
        """``images`` float ``(H, W, 3)`` or ``(N, H, W, 3)`` in [0, 1] -> float32 ``(..., C)``
        descriptors as the run trained them (:func:`dense`)."""
        return np.asarray(dense(self.variables, images, group_sizes=self.group_sizes,
                                l2_normalize=self.l2_normalize, padding=padding, tile=tile), np.float32)

    def jitted(self, compiler_options: tuple[tuple[str, Any], ...] = ()) -> Callable[[Any, jax.Array], jax.Array]:
        """The compiled batched form ``(variables, images) -> descriptors`` (:func:`jitted_dense`)."""
        return jitted_dense(self.group_sizes, self.l2_normalize, compiler_options)


# Run identity: what a training run is, rebuilt from its seed and config alone (the trainer
# starts from it, init:RUN and the evaluation of a run read it back).


def channel_groups(config: Mapping[str, Any], n_dims: int) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """``(group sizes, strategy names)`` of a saved run config (one unnamed group when the
    config names no strategies, or more than there are channels)."""
    names = tuple(str(s) for s in config.get("strategies") or ())
    if not names or len(names) > n_dims:
        return (n_dims,), ()
    return strategies_lib.split_channels(n_dims, len(names)), names


def run_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(init_key, step_key)`` of a run with ``seed`` (the step key is folded with the step
    number inside the update step). ``seed`` must be in ``[0, 2**32)``: ``jax.random.key``
    wraps larger seeds, which would silently repeat another run's keys."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"seed: must be an integer in [0, 2**32), got {seed!r}")
    init_key, step_key = jax.random.split(jax.random.key(seed))
    return init_key, step_key


def initial_variables(
    key: jax.Array, n_dims: int, *, descriptor_init_scale: float = 1.0, standardize_input: bool = False
) -> dict[str, Any]:
    """The network a run starts from: :func:`sand_jax.init` (with its input standardisation
    layer when ``standardize_input``), with the final 1x1 kernel scaled by
    ``descriptor_init_scale`` (so that initial descriptor distances are near the margins)."""
    variables = init(key, n_dims, standardize_input=standardize_input)
    if descriptor_init_scale != 1.0:
        final = variables["params"]["final"]
        variables["params"] = {
            **variables["params"],
            "final": {"kernel": final["kernel"] * descriptor_init_scale},
        }
    return variables


def random_variables(n_dims: int, seed: int = 0) -> dict[str, Any]:
    """Random-init variables of ``n_dims`` (1..:data:`MAX_RANDOM_DIMS`) channels from ``seed``
    (0..:data:`SEED_LIMIT` - 1), cached: initialising compiles the network once per n_dims.

    Raises:
      ModelSpecError: ``n_dims`` or ``seed`` not an integer in its range (one line, named).
    """
    for name, value, hi in (("n_dims", n_dims, MAX_RANDOM_DIMS + 1), ("seed", seed, SEED_LIMIT)):
        low = 1 if name == "n_dims" else 0
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value < hi:
            raise ModelSpecError(f"random_variables: {name} must be an integer in [{low}, {hi}), got {value!r}")
    return _random_variables(n_dims, seed)


@functools.lru_cache(maxsize=None)
def _random_variables(n_dims: int, seed: int) -> dict[str, Any]:
    return init(jax.random.key(seed), n_dims)


def split_label(arg: str) -> tuple[str, str]:
    """``[LABEL=]MODEL`` -> ``(label, spec)``, ``label`` ``''`` where the argument has no
    ``=``. The label is what precedes the first ``=``.

    Raises:
      ModelSpecError: an empty or blank LABEL (``=random:8``: a default label would be taken
        silently), or a LABEL with leading or trailing spaces.
    """
    label, sep, spec = arg.partition("=")
    if not sep:
        return "", arg
    if not label.strip():
        raise ModelSpecError(f"{arg!r}: empty LABEL before '=' (write LABEL=MODEL, or MODEL alone)")
    if label != label.strip():
        raise ModelSpecError(f"{arg!r}: LABEL {label!r} has leading or trailing spaces")
    return label, spec


def absolute_spec(spec: str) -> str:
    """``spec`` with the path it names made absolute (``init:runs/a`` -> ``init:/cwd/runs/a``;
    ``random:`` and ``pretrained:`` specs unchanged), so that a run storing it (``--init-from``)
    names the same network from any folder. ``''`` stays ``''``."""
    if not spec or spec.startswith(_NOT_PATHS):
        return spec
    prefix = "init:" if spec.startswith("init:") else ""
    path = spec[len(prefix):]
    return prefix + os.path.abspath(path) if path.strip() else spec


def _random_spec(spec: str) -> tuple[int, int]:
    """``random:N[:SEED]`` -> ``(N, SEED)``.

    Digits only: '-1', '+8', '8_0', ' 8' and a seed beyond 2**32 are refused, not read by
    int() as something else (or raised as an OverflowError inside JAX)."""
    found = _RANDOM.fullmatch(spec)
    n_dims = int(found.group(1)) if found else 0
    seed = int(found.group(2)) if found and found.group(2) is not None else 0
    if not found or not 1 <= n_dims <= MAX_RANDOM_DIMS or not seed < SEED_LIMIT:
        raise ModelSpecError(f"{spec!r}: expected random:N or random:N:SEED with N in 1..{MAX_RANDOM_DIMS} "
                             "and SEED in 0..2**32-1 (decimal digits)")
    return n_dims, seed


def check_spec(spec: str) -> None:
    """Refuses what the MODEL string alone shows to be wrong, reading no file and building no
    network (so a command can check every MODEL before its slow steps): an empty MODEL, a
    ``random:`` spec outside ``random:N[:SEED]`` and its bounds, a ``pretrained:`` name that
    is not a plain name. Whether the files it names exist is :func:`load_model_spec`'s to say.

    Raises:
      ModelSpecError: one line naming the argument.
    """
    if not isinstance(spec, str):
        raise ModelSpecError(f"MODEL must be a string, got {type(spec).__name__}")
    if not spec.strip() or spec.strip() in ("init:", "random:", "pretrained:"):
        # An empty path would silently mean the current directory.
        raise ModelSpecError(f"{spec!r}: empty MODEL (expected a {MODEL_HELP})")
    if spec.startswith("random:"):
        _random_spec(spec)
    elif spec.startswith("pretrained:"):
        name = spec[len("pretrained:"):]
        if "/" in name or "\\" in name or name.startswith("."):
            raise ModelSpecError(f"{spec!r}: NAME must be a plain model name, e.g. pretrained:32D-GL")


def load_model_spec(spec: str, *, random_key: jax.Array | None = None) -> Model:
    """Resolves one MODEL string (module docstring) to a :class:`Model`.

    Args:
      spec: the MODEL string.
      random_key: draws ``random:N`` (without a SEED) from this key instead of seed 0, so that
        a run's random branch follows the run's own seed (``random:N:SEED`` keeps its seed).

    Raises:
      ModelSpecError: an empty string, a malformed ``random:`` spec, a path that does not
        exist, an ``init:`` run whose config cannot be rebuilt.
      sand_jax.checkpoint.CheckpointError: a path that is not a readable checkpoint.
    """
    check_spec(spec)
    if spec.startswith("random:"):
        n_dims, seed = _random_spec(spec)
        if random_key is not None and spec.count(":") == 1:
            variables = init(random_key, n_dims)
        else:
            variables = random_variables(n_dims, seed)
        return Model(variables, "random", spec, f"random-init {n_dims}D", {"n_dims": n_dims}, (n_dims,))
    if spec.startswith("init:"):
        return _initial_model(spec)
    if spec.startswith("pretrained:"):
        name = spec[len("pretrained:"):]
        try:
            variables, config = pretrained.load(name)
        except pretrained.PretrainedError as e:
            raise ModelSpecError(f"{spec}: {e}") from None
        sizes, names = channel_groups(config, n_dims_of(variables))
        return Model(variables, "pretrained", spec, f"pretrained {name}", config, sizes, names)
    path = Path(spec)
    if not path.exists():
        raise ModelSpecError(f"{spec}: no such run directory, checkpoint or file")
    if path.is_file():
        variables = checkpoint.load_torch(path)
        n_dims = n_dims_of(variables)
        config = {"n_dims": n_dims, "source": str(path)}
        return Model(variables, "torch", spec, path.stem, config, (n_dims,))
    variables, config = checkpoint.load(path)
    sizes, names = channel_groups(config, n_dims_of(variables))
    run = path.absolute()
    label = (
        f"{run.parent.parent.name}@{run.name}"
        if run.parent.name == checkpoint.CHECKPOINT_SUBDIR
        else run.name
    )
    return Model(variables, "run", spec, label, config, sizes, names)


def _initial_model(spec: str) -> Model:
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
        init_key, _ = run_keys(seed)
    except ValueError as e:
        raise ModelSpecError(f"{spec}: the run's config cannot be rebuilt ({e})") from None
    start = stored.get("init_from") or ""
    if start:  # a run fine-tuned from another network starts from that network
        if start.startswith("init:") or Path(start).absolute() == run.absolute():
            raise ModelSpecError(f"{spec}: the run starts from {start!r}, which cannot be rebuilt here")
        if not start.startswith(_NOT_PATHS) and not os.path.isabs(start):
            # Stored before --init-from was stored absolute: relative to a folder nobody
            # recorded, so here it could name another run (or none).
            raise ModelSpecError(f"{spec}: the run starts from the relative path {start!r}, which names "
                                 "no particular folder; load the network it started from instead")
        variables = load_model_spec(start).variables
        if stored.get("standardize_input"):
            variables = with_input_standardization(variables)
    else:
        variables = initial_variables(init_key, n_dims, descriptor_init_scale=scale,
                                      standardize_input=bool(stored.get("standardize_input")))
    sizes, names = channel_groups(stored, n_dims)
    config_row = {**stored, "step": 0}  # the network before its first update
    label = f"init of {run.absolute().name}"
    return Model(variables, "init", spec, label, config_row, sizes, names)
