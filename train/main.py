"""``python -m train.main [--preset 32D-G] [--workdir DIR] [--steps N] [--seed N] [--data SOURCE]``

Trains a SAND feature network. With no arguments: the default 32D-G preset for about 10
minutes on a 2-core CPU, on self-supervised homography pairs of scikit-image's bundled photos,
then a short held-out evaluation. Every config field is a flag (``--help`` lists them). Running
the same command with the same ``--workdir`` resumes the run exactly.

Exit codes: 0 done, 2 bad settings (nothing written), 3 the run stopped on a non-finite loss.
"""

from __future__ import annotations

import sys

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
    except (ConfigError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
