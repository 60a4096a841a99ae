"""Atomic file writes: write a sibling temporary file, fsync, then rename over the target.

A crash or a full disk leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

from crowdface.errors import CrowdfaceError

LOCK_FILE = ".crowdface.lock"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    directory = path.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise CrowdfaceError(f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise CrowdfaceError(f"cannot write {path}: {exc.strerror or exc}") from exc


@contextmanager
def atomic_file(path: Path):
    """For writers that must write a file themselves (usd-core, Blender): yields a sibling
    temporary path with the target's suffix (the writer picks its format by it); when the
    block ends the file is fsynced and renamed over `path`, and on any error removed."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise CrowdfaceError(f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


@contextmanager
def folder_lock(directory: Path):
    """An exclusive lock on a crowd folder across processes (two studios, a studio and the
    CLI): a read-modify-write inside it sees every write that finished before it.
    POSIX advisory locking (fcntl.flock) on a hidden file; it is released when the process
    dies, so a killed writer never leaves the folder locked. A thread that holds it already
    goes on (a load inside an edit may finish a killed run's swap, which takes the lock too:
    flock on a second handle would wait on the first for ever)."""
    import fcntl

    directory = Path(directory)
    key = os.path.realpath(directory)
    held = _held_folders.__dict__.setdefault("paths", set())
    if key in held:
        yield
        return
    try:
        directory.mkdir(parents=True, exist_ok=True)
        handle = open(directory / LOCK_FILE, "a+b")
    except OSError as exc:
        raise CrowdfaceError(f"cannot write {directory}: {exc.strerror or exc}") from exc
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        held.add(key)
        # Writers of this folder's files hold this lock, so a temporary file or folder found
        # now is the leftover of a writer that was killed: nothing will finish it.
        for pattern in (".*.tmp", ".*.tmp.*"):  # atomic_write_bytes's and atomic_file's, staged folders
            for leftover in directory.glob(pattern):
                if leftover.is_dir() and not leftover.is_symlink():
                    shutil.rmtree(leftover, ignore_errors=True)
                else:
                    leftover.unlink(missing_ok=True)
        yield
    finally:
        held.discard(key)
        handle.close()  # closing releases the lock


_held_folders = threading.local()  # the folders (real paths) each thread holds folder_lock on
