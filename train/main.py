"""``python -m train.main [--preset 32D-G] [--workdir DIR] [--steps N] [--seed N] [--data SOURCE]``

Trains a SAND feature network. With no arguments: the default 32D-GL preset for 200 steps
(about 8-9 minutes on a 2-core CPU) on rendered 3D scenes, then a short held-out evaluation.
Every config field is a flag (``--help`` lists them). Running the same command with the same
``--workdir`` resumes the run exactly, from its newest intact checkpoint.

Exit codes: 0 done, 2 bad settings or unusable data or checkpoints (nothing written), 3 the
run stopped on a non-finite loss.
"""

from __future__ import annotations

import sys

from sand_jax.checkpoint import CheckpointError
from sand_jax.data.record import DataError
from train.config import ConfigError, parse_args


def main(argv: list[str] | None = None) -> int:
    try:
        config, workdir = parse_args(argv)
        from train.trainer import TrainingError, train_and_evaluate  # heavy: after flag checks

        try:
            train_and_evaluate(config, workdir)
        except TrainingError as e:
            print(f"error: {e}", file=sys.stderr)
            return 3
    except (ConfigError, DataError, CheckpointError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
