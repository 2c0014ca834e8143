"""Atomic file writes: a reader, or a study resumed after a crash, sees the old file or the new one."""

from __future__ import annotations

import ctypes
import errno
import glob
import math
import os
import shutil
import sys
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import numpy as np

from morphcomp import limits
from morphcomp.errors import MorphcompError, first_line

# Read once: os.umask can only be read by setting it, which is not safe while threads write files.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class LinkRefused(MorphcompError):
    """A symbolic link where morphcomp reads or writes a study's or a run's file: a study folder
    someone sent could otherwise make a report embed, or a command overwrite, any file of yours."""

    def __init__(self, path: Path) -> None:
        super().__init__(
            f"{path} is a symbolic link; morphcomp follows no link inside a study or run folder: "
            "replace it with the file or folder itself"
        )


def refuse_links(folder: Path) -> None:
    """Raises :class:`LinkRefused` naming the first symbolic link under ``folder``, or ``folder`` itself."""
    folder = Path(folder)
    if folder.is_symlink():
        raise LinkRefused(folder)
    for parent, folders, files in os.walk(folder):
        for name in sorted(folders + files):
            if os.path.islink(os.path.join(parent, name)):
                raise LinkRefused(Path(parent) / name)


def read_inside(root: Path, relative: str) -> bytes:
    """The bytes of the file ``root/relative``, opened without following a link in ``relative``.

    Each folder of ``relative`` and the file are opened with ``O_NOFOLLOW`` relative to the one
    before, so no link, however placed or however swapped in meanwhile, leads the read outside
    ``root``.

    Raises:
        LinkRefused: a part of ``relative`` is a symbolic link.
        FileNotFoundError: there is no such file.
    """
    parts = Path(relative).parts
    if not parts or Path(relative).is_absolute() or ".." in parts:
        raise MorphcompError(f"{relative!r} is not a path inside {root}")
    opened = [os.open(root, os.O_RDONLY | os.O_DIRECTORY)]
    try:
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            flags = os.O_RDONLY | os.O_NOFOLLOW | (0 if last else os.O_DIRECTORY)
            try:
                opened.append(os.open(part, flags, dir_fd=opened[-1]))
            except OSError as err:
                if err.errno in (errno.ELOOP, errno.ENOTDIR) and os.path.islink(
                    Path(root, *parts[: depth + 1])
                ):
                    raise LinkRefused(Path(root, *parts[: depth + 1])) from None
                raise
        with os.fdopen(os.dup(opened[-1]), "rb") as handle:
            return handle.read()
    finally:
        for fd in opened:
            os.close(fd)


class UnreadableArchive(ValueError):
    """A file that is not a readable ``.npz`` archive of plain arrays."""


def read_plain_npz(
    path: Path, *, keys: Sequence[str] | None = None, max_elements: int | None = None
) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file, read without unpickling anything and with every size bounded.

    Each array's header is read before its data: an object array is refused unread, and so is one
    with more elements than :data:`morphcomp.limits.ARRAY_ELEMENTS` (or ``max_elements``) or more
    data than its zip entry can hold; the entries' uncompressed sizes together must stay within
    :data:`morphcomp.limits.FILE_BYTES`. So a small hostile file cannot make this allocate much.

    Args:
        path: the file.
        keys: the arrays to read (those of them present); default all.
        max_elements: a tighter bound on each array's elements.

    Raises:
        UnreadableArchive: the file cannot be read, is not an ``.npz`` archive (a bare ``.npy``, a
            truncated or garbage zip), holds an object array, or an array or the whole is over its
            limit; the message, one line, says which.
    """
    element_bound = min(limits.ARRAY_ELEMENTS.value, max_elements or limits.ARRAY_ELEMENTS.value)
    try:
        with open(path, "rb") as handle:
            if handle.read(len(np.lib.format.MAGIC_PREFIX)) == np.lib.format.MAGIC_PREFIX:
                raise ValueError("a single array, not an .npz archive")
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
            total = sum(entry.file_size for entry in entries)
            if total > limits.FILE_BYTES.value:
                raise ValueError(
                    f"{total:,} bytes uncompressed, over the limit of {limits.FILE_BYTES.value:,} "
                    f"(raise it with {limits.FILE_BYTES.variable}=N)"
                )
            arrays = {}
            for entry in entries:
                name = entry.filename.removesuffix(".npy")
                if keys is not None and name not in keys:
                    continue
                with archive.open(entry) as member:
                    _check_npy_header(member, entry.file_size, element_bound)
                with archive.open(entry) as member:
                    arrays[name] = np.lib.format.read_array(member, allow_pickle=False)
            return arrays
    except (OSError, ValueError, EOFError, KeyError, NotImplementedError, RuntimeError, MemoryError,
            OverflowError, zipfile.BadZipFile, zlib.error) as err:  # fmt: skip
        raise UnreadableArchive(first_line(err)) from None


def _check_npy_header(member: BinaryIO, entry_bytes: int, element_bound: int) -> None:
    """Raises ValueError if the ``.npy`` member's header declares an object array, more than
    ``element_bound`` elements, or more data than the entry's ``entry_bytes``."""
    version = np.lib.format.read_magic(member)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(member)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(member)
    else:
        raise ValueError(f"an .npy entry of format version {version}, which morphcomp does not read")
    if dtype.hasobject:
        raise ValueError("an object array, which could run code when read; it is not loaded")
    elements = math.prod(shape)
    if elements > element_bound:
        raise ValueError(
            f"an array of {elements:.3g} elements, over the limit of {element_bound:,} "
            "(raise it with MORPHCOMP_LIMIT_ARRAY_ELEMENTS=N)"
        )
    if elements * dtype.itemsize > entry_bytes:
        raise ValueError(f"an array header declaring {elements:.3g} elements, more than its entry holds")


def check_writable_parent(path: Path, flag: str = "--out") -> None:
    """Raises a one-line MorphcompError unless a file or folder can be made beside ``path``: its
    folder (made if missing) takes a new file. Commands call it before hours of work or heavy
    imports, so that an ``--out`` under a file, on a read-only or virtual file system, or without
    permission is refused at once."""
    parent = Path(path).absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".morphcomp-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise MorphcompError(
            f"cannot write {path} ({err.strerror or first_line(err)} in {parent}): choose another {flag}"
        ) from None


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
        if pid_text.isdigit() and not process_alive(int(pid_text)) and stale.is_dir():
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


def process_alive(pid: int) -> bool:
    """Whether a process of that PID exists (under any user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, under another user
    return True
