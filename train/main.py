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

from train.config import parse_command
from train.rundir import exit_status
from train.trainer import train_and_evaluate


def main(argv: list[str] | None = None) -> int:
    def run() -> None:
        config, workdir, options = parse_command(argv)
        train_and_evaluate(config, workdir, data_cache=options["data_cache"])

    return exit_status(run)


if __name__ == "__main__":
    sys.exit(main())
