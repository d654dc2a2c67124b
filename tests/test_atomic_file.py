"""Files written whole or not at all; output paths checked before a run."""
from __future__ import annotations

import gzip
import os
import stat
from pathlib import Path

import pytest

from tracker_daemon.files.atomic import check_output_path, write_atomic


def test_write_replaces_whole_and_leaves_nothing_behind(tmp_path):
    target = tmp_path / "sub" / "stats.json"
    write_atomic(target, "first\n")
    write_atomic(target, "second\n")
    assert target.read_text() == "second\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["stats.json"]
    write_atomic(tmp_path / "x.bvh.gz", "MOTION\n", gzip_level=6)
    assert gzip.decompress((tmp_path / "x.bvh.gz").read_bytes()) == b"MOTION\n"
    if os.name == "posix":  # the permissions of a plain open(), not mkstemp's 0600
        umask = os.umask(0)
        os.umask(umask)
        assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_a_folder_in_the_way_is_refused_and_nothing_is_written(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(IsADirectoryError):
        write_atomic(tmp_path / "out", "x")
    assert list((tmp_path / "out").iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_check_output_path(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    assert check_output_path(tmp_path / "new" / "deeper" / "s.json", "--stats-json") is None  # creatable
    assert check_output_path(tmp_path / "afile", "--out") is None  # replaced on success
    assert check_output_path(tmp_path / "adir", "--out") == f"--out {tmp_path / 'adir'}: is a folder, not a file"
    msg = check_output_path(tmp_path / "afile" / "s.json", "--bvh-out")
    assert msg == f"--bvh-out {tmp_path / 'afile' / 's.json'}: {tmp_path / 'afile'} is a file, not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]  # the check creates nothing


def test_the_windows_probe_makes_a_file_and_leaves_none(tmp_path):
    """Windows' ``os.access`` says every folder is writable; there :func:`can_create_in` makes a temporary file
    and removes it. The probe itself, here: yes in a writable folder (nothing left behind), no where the
    kernel refuses any new file (``/proc``, even to root; Linux only)."""
    import sys

    from tracker_daemon.files.atomic import _probe

    assert _probe(tmp_path) is True and list(tmp_path.iterdir()) == []
    if sys.platform.startswith("linux"):
        assert _probe(Path("/proc")) is False
