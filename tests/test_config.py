"""train.config bounds on resource-sized options and the distributed wait (issue 29 M1-M3)."""

import os
import socket
import subprocess
import sys
import time

import pytest

from train import config as config_lib
from train.trainer import wait_for_coordinator


def parse(*argv):
    return config_lib.parse_args(list(argv))[0]


@pytest.mark.parametrize(
    "argv, field",
    [
        (("--hard-negatives", "1000000"), "hard-negatives"),   # M1: OOM-killed at 16 GB before
        (("--negatives", "5000"), "negatives"),
        (("--positives", "10000000"), "positives"),
        (("--data-workers", str((os.cpu_count() or 1) + 1)), "data-workers"),   # M3
        (("--distributed", "true", "--coordinator-address", "localhost:99999",
          "--num-processes", "2", "--process-id", "1"), "coordinator-address"),  # M2
        (("--distributed", "true", "--coordinator-address", ":8476",
          "--num-processes", "2", "--process-id", "1"), "coordinator-address"),
        (("--distributed-timeout", "0"), "distributed-timeout"),
        (("--whole-image-stride", "0"), "whole-image-stride"),
        (("--whole-image-weight", "1", "--whole-image-temperatures", "0.1"), "whole-image-temperatures"),
        (("--conv-impl", "cudnn"), "conv-impl"),
    ],
)
def test_resource_bounds_are_refused(argv, field):
    with pytest.raises(config_lib.ConfigError, match=field):
        parse(*argv)


def test_bounds_are_stated_in_help():
    text = config_lib.build_parser().format_help()
    for bound in (f"--negatives..{config_lib.MAX_NEGATIVES}", "at most the CPU count", "port 1..65535"):
        assert bound in " ".join(text.split())


def test_whole_image_defaults():
    c = parse("--whole-image-weight", "0.5")
    assert c.whole_image_temperatures == (config_lib.WHOLE_IMAGE_TEMPERATURE,) * 2
    assert parse().whole_image_temperatures == ()  # the paper's loss alone by default


def test_conv_impl_default_keeps_recorded_arithmetic():
    assert parse().conv_impl == "custom"  # every recorded run's arithmetic
    assert parse("--conv-impl", "onednn").conv_impl == "onednn"


def test_wait_for_coordinator_is_bounded_and_one_line():
    with socket.socket() as s:  # a port nobody listens on: bind, then close
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(config_lib.ConfigError, match=f"nothing answered at 127.0.0.1:{port} within") as e:
        wait_for_coordinator(f"127.0.0.1:{port}", 1.0, poll=0.2)
    assert time.monotonic() - t0 < 10 and "\n" not in str(e.value)
    with socket.socket() as server:  # a listener answers at once
        server.bind(("127.0.0.1", 0))
        server.listen()
        wait_for_coordinator(f"127.0.0.1:{server.getsockname()[1]}", 1.0)


def test_cli_unreachable_coordinator_exits_2_in_one_line(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.run(
        [sys.executable, "-m", "train.main", "--workdir", str(tmp_path / "run"), "--distributed", "true",
         "--coordinator-address", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
         "--distributed-timeout", "1"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "nothing answered" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()
