"""Writes that become visible only when complete: temp file in the same folder, fsync, rename.

A reader never sees a half-written file; a crash leaves at most a `.tmp-*` file that the next write
of the same path replaces and that readers ignore (names starting with `.`).

What these write gets the modes of any file the process creates (0644 / 0755 under umask 022), not
tempfile's private 0600 / 0700: a run directory on shared storage is read by other users' jobs.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Iterator


def _process_umask() -> int:
    """The umask, read without changing it where Linux shows it (/proc); elsewhere set and restored
    once, at import, before this module's writers run."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _process_umask()
FILE_MODE = 0o666 & ~_UMASK
DIR_MODE = 0o777 & ~_UMASK


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is fsynced and renamed onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".tmp-{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, FILE_MODE)
    finally:
        os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def replace_text(path: Path, text: str) -> None:
    """`text` at `path`, visible only when complete (a temporary file renamed onto it), but not forced
    to disk: proof against a crash of the process, not of the machine, where the newest such files
    may come back missing or empty. For bookkeeping whose loss only means work looked at again (a
    task's journal and completion marker), whose readers treat a file they cannot parse as absent.
    Without the two disk flushes of `atomic_path` it costs a few system calls; nor does it sweep stale
    temporaries: the caller does (`remove_stale_temporaries`) where the folder is not removed whole
    when the work it tracks completes."""
    path = Path(path)
    # One name per writing thread: the same path has one writer at a time, and a leftover of a dead
    # writer with the same name is simply overwritten.
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}-{threading.get_native_id()}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC
    try:
        fd = os.open(tmp, flags, 0o666)  # the umask applies, as to any file the process creates
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, flags, 0o666)
    try:
        os.write(fd, text.encode("utf-8"))
    finally:
        os.close(fd)
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success it replaces `path` whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{path.name}.", dir=path.parent))
    try:
        os.chmod(tmp, DIR_MODE)
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def remove_stale_temporaries(path: Path) -> None:
    """Drop what a killed writer of `path` left behind (each path has one writer at a time)."""
    for stale in path.parent.glob(f".tmp-{glob.escape(path.name)}.*"):
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


def fsync_file(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
