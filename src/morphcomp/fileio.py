"""Atomic file writes: a reader, or a study resumed after a crash, sees the old file or the new one."""

from __future__ import annotations

import ctypes
import errno
import glob
import os
import shutil
import sys
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

# Read once: os.umask can only be read by setting it, which is not safe while threads write files.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class UnreadableArchive(ValueError):
    """A file that is not a readable ``.npz`` archive of plain arrays."""


def read_plain_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read without unpickling anything (``allow_pickle=False``).

    Raises:
        UnreadableArchive: the file cannot be read, is not an ``.npz`` archive (a bare ``.npy``, a
            truncated or garbage zip), or holds an object array; the message says which.
    """
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise UnreadableArchive(str(err)) from None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates the file private (0600); a result file should get the usual umask mode.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def fsync_dir(path: Path) -> None:
    """Makes the entries of a folder (files created or renamed in it) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """Makes every file under ``root``, and the folders holding them, durable."""
    for folder, _, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(folder))


def atomic_write_text(path: Path, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode())


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def exchange_paths(first: Path, second: Path) -> bool:
    """Swaps two existing paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns:
        False where the system or file system cannot (not Linux, an old libc or kernel, or a file
        system without the flag); the caller then falls back to two renames.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    renameat2.restype = ctypes.c_int
    if renameat2(_AT_FDCWD, os.fsencode(first), _AT_FDCWD, os.fsencode(second), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(second))


def replace_folder(new: Path, target: Path) -> None:
    """Puts the complete folder ``new`` at ``target``, replacing any folder there.

    A reader sees the old folder or the new one, never neither: on Linux the two are exchanged in
    one atomic rename and the old one is then removed; elsewhere the old folder is moved aside
    first, which leaves a short window without ``target``.
    """
    new, target = Path(new), Path(target)
    if not target.exists():
        os.replace(new, target)
        return
    if exchange_paths(new, target):
        shutil.rmtree(new)  # now the old folder
        return
    retired = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
    os.replace(target, retired / target.name)
    try:
        os.replace(new, target)
    except OSError:
        os.replace(retired / target.name, target)
        raise
    finally:
        if target.exists():
            shutil.rmtree(retired, ignore_errors=True)


def make_staging_dir(target: Path, tag: str) -> Path:
    """An empty folder beside ``target`` to build its new content in, before a rename puts it in place.

    Its name, ``.<target>.<tag>-<pid>-<random>``, records the process that made it. A process killed
    before its rename leaves its staging folder behind; the next call for the same target and tag
    removes those whose process is gone (never one of a process still running).

    Args:
        target: the folder the staged content will replace.
        tag: what is staged (e.g. ``report``), so commands that stage beside one folder stay apart.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{target.name}.{tag}-"
    for stale in target.parent.glob(glob.escape(prefix) + "*"):
        pid_text = stale.name[len(prefix) :].split("-", 1)[0]
        if pid_text.isdigit() and not _process_alive(int(pid_text)) and stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=f"{prefix}{os.getpid()}-"))
    # mkdtemp makes the folder private; what it becomes (a run, a report) is shared like any other.
    staging.chmod(0o777 & ~_UMASK)
    return staging


@contextmanager
def staged_folder(target: Path, tag: str) -> Iterator[Path]:
    """Builds a folder's new content beside it, then puts it in place whole.

    Yields an empty staging folder (:func:`make_staging_dir`); when the block ends without an
    exception, the staging folder replaces ``target`` (:func:`replace_folder`), so a reader sees
    the old folder or the new one, never a half-written one. On an exception the staging folder is
    removed and ``target`` is left as it was. Runs, MAP-Elites archives, reports and the study
    store's run folders are all written this way.
    """
    target = Path(target)
    staging = make_staging_dir(target, tag)
    try:
        yield staging
        replace_folder(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, under another user
    return True
