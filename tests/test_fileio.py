"""taskmp_drake.fileio: atomic writes that never follow symlinks, and exclusive folder locks."""

import os
import subprocess
import sys

import pytest

from taskmp_drake.fileio import FolderLock, LockedError, atomic_open, atomic_write


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write(p, "old")
    atomic_write(p, b"new")
    assert p.read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]


def test_failed_write_keeps_old_file(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(p, "wb") as fh:
            fh.write(b"half")
            raise RuntimeError("killed")
    assert p.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["a.bin"]


def test_symlink_at_target_is_replaced_not_followed(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("precious")
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "a.txt").symlink_to(outside)
    atomic_write(folder / "a.txt", "new")
    assert outside.read_text() == "precious"
    assert not (folder / "a.txt").is_symlink()


def test_bad_input():
    with pytest.raises(TypeError):
        atomic_write("/tmp/x", 3)
    with pytest.raises(ValueError):
        with atomic_open("/tmp/x", "ab"):
            pass


def test_folder_lock_excludes_other_process(tmp_path):
    code = ("import sys; from taskmp_drake.fileio import FolderLock, LockedError\n"
            "try:\n    FolderLock(sys.argv[1]).acquire()\nexcept LockedError as e:\n"
            "    print(e); sys.exit(3)\n")
    with FolderLock(tmp_path) as lock:
        assert lock.held
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
        assert r.returncode == 3 and "in use by another run" in r.stdout
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0


def test_lock_file_symlink_refused(tmp_path):
    (tmp_path / ".lock").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(OSError):
        FolderLock(tmp_path).acquire()
    assert not (tmp_path / "elsewhere").exists()
