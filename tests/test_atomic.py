"""sand_jax.atomic: a file appears whole or not at all, and a failed write leaves no trace."""

import re
import os
import stat

import pytest

from sand_jax.atomic import atomic_path, check_folder, folder_obstacle, write_bytes_atomic, write_text_atomic


def test_new_content_arrives_whole_with_a_plain_files_mode(tmp_path):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    data = bytes(range(256)) * 1000
    write_bytes_atomic(path, data)
    assert path.read_bytes() == data
    write_text_atomic(path, "ünïcode\n")
    assert path.read_text() == "ünïcode\n"
    assert os.listdir(tmp_path) == ["out.bin"]  # no temporary file left beside it
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0o600


def test_a_failure_mid_write_keeps_the_old_file_and_removes_the_temporary_one(tmp_path):
    path = tmp_path / "result.json"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(path) as tmp:
            assert os.path.dirname(tmp) == str(tmp_path)  # same folder: the rename is atomic
            with open(tmp, "w") as f:
                f.write("half of the new")
            assert path.read_text() == "old"  # nothing under the final name before the rename
            raise RuntimeError("disk full")
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["result.json"]
    with pytest.raises(KeyboardInterrupt):  # an interrupt cleans up too
        with atomic_path(tmp_path / "new.txt") as tmp:
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["result.json"]


def test_bad_arguments_are_refused_before_any_file_is_made(tmp_path):
    with pytest.raises(TypeError, match="data must be bytes; got str"):
        write_bytes_atomic(tmp_path / "a", "text")
    with pytest.raises(TypeError, match="text must be a str; got bytes"):
        write_text_atomic(tmp_path / "a", b"bytes")
    with pytest.raises(FileNotFoundError):  # the folder must exist
        write_text_atomic(tmp_path / "missing" / "a", "x")
    assert os.listdir(tmp_path) == []


def test_folder_obstacle_names_what_stands_in_the_way(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("mine")
    locked = tmp_path / "locked"
    locked.mkdir()
    assert folder_obstacle(tmp_path / "new" / "deeper") is None  # creatable
    assert folder_obstacle(tmp_path) is None  # an existing writable folder
    assert folder_obstacle(blocker) == ("file", blocker)
    assert folder_obstacle(blocker / "sub" / "x") == ("under_file", blocker)
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        if os.access(locked, os.W_OK):  # root writes anywhere: no read-only case to see
            pytest.skip("this user can write into read-only folders")
        assert folder_obstacle(locked / "out") == ("read_only", locked)
    finally:
        locked.chmod(stat.S_IRWXU)
    assert blocker.read_text() == "mine"


def test_check_folder_raises_the_callers_error_worded_for_the_obstacle(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("mine")
    words = dict(file="{path} is a file", under_file="{path}: {where} is in the way", read_only="{where} locked")
    check_folder(tmp_path / "new", KeyError, **words)  # creatable: nothing raised
    with pytest.raises(LookupError, match=rf"^{re.escape(str(blocker))} is a file$"):
        check_folder(blocker, LookupError, **words)
    with pytest.raises(LookupError, match=rf"^{re.escape(str(blocker / 'x'))}: {re.escape(str(blocker))} is in the way$"):
        check_folder(str(blocker / "x"), LookupError, **words)  # the path as given
    assert blocker.read_text() == "mine"
