"""A stand-in for the C++ compiler in the native-cache tests (tests/test_onednn.py,
tests/test_sgm_native.py): it "builds" by copying the library the test process already built
with the real compiler (``$SAND_TEST_GOOD_LIBRARY``) to the ``-o`` path, so that a rebuild takes
no compile time."""

import stat
from pathlib import Path

_COPYING_CXX = """#!/bin/sh
while [ $# -gt 0 ]; do
  if [ "$1" = -o ]; then cp "$SAND_TEST_GOOD_LIBRARY" "$2"; exit 0; fi
  shift
done
exit 1
"""


def copying_cxx(folder: Path) -> Path:
    """Writes the stand-in compiler into ``folder`` and returns its path (for ``$CXX``)."""
    cxx = Path(folder) / "copying-cxx"
    cxx.write_text(_COPYING_CXX)
    cxx.chmod(cxx.stat().st_mode | stat.S_IXUSR)
    return cxx
