"""Safe outputs: atomic writes, checks before the work, and one writer per output.

Every file the package produces is written to a temporary file beside its target and renamed into
place, so an interrupted or failed write never leaves a partial file and keeps the previous one.
:func:`check_output_file` and :func:`check_output_dir` check, before any work, that an output can
be written there (a probe file is created and removed); :func:`output_lock` holds a lock file
beside an output for a run, so that a second run writing the same output is refused;
:func:`add_commit_check` lets a process that must stop writing (a worker whose launcher has
ended, :mod:`distil_jax.parallel`) veto every commit.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import tempfile
from collections.abc import Callable, Iterator
from typing import BinaryIO

from .errors import UserInputError

__all__ = [
    "add_commit_check",
    "atomic_file",
    "atomic_write",
    "check_output_file",
    "check_output_dir",
    "check_writable",
    "output_lock",
]

#: Errors of the file system rather than of the program: a full disk or quota, a read-only or
#: refusing file system. A write failing with one of them is a one-line UserInputError.
_STORAGE_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.EIO}
)

#: Called with the target's path just before each atomic write renames its file into place.
_COMMIT_CHECKS: list[Callable[[str], None]] = []


def add_commit_check(check: Callable[[str], None]) -> None:
    """Call ``check(path)`` just before every later atomic write of this process commits
    ``path``; an exception it raises stops that write (``path`` is unchanged and no temporary
    file is left) and propagates."""
    _COMMIT_CHECKS.append(check)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, *, make_dirs: bool = True) -> Iterator[BinaryIO]:
    """A binary file handle whose contents replace ``path`` only when the block succeeds.

    ``make_dirs``: create the parent directory; otherwise a missing one is a FileNotFoundError.

    **Raises** UserInputError when the file system refuses the write (a full disk, a read-only
    or refusing file system), or what a check of :func:`add_commit_check` raises; ``path`` is
    then unchanged and no temporary file is left.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if make_dirs:
        os.makedirs(directory, exist_ok=True)
    elif not os.path.isdir(directory):
        raise FileNotFoundError(f"output directory {directory} does not exist.")
    try:
        fd, tmp = tempfile.mkstemp(
            dir=directory, prefix=f".{os.path.basename(path)}.", suffix=".tmp"
        )
    except OSError as err:
        storage = _storage_error(err, path)
        if storage is None:
            raise
        raise storage from err
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        for check in _COMMIT_CHECKS:
            check(path)
        os.replace(tmp, path)
        _fsync_dir(directory)  # the rename is on disk before anything written after it
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        storage = _storage_error(err, path) if isinstance(err, OSError) else None
        if storage is None:
            raise
        raise storage from err


def _storage_error(err: OSError, path: str) -> UserInputError | None:
    """The one-line error for a write of ``path`` the file system refused, else None."""
    if err.errno not in _STORAGE_ERRNOS:
        return None
    return UserInputError(
        f"could not write {path}: {err.strerror}; any previous file there is unchanged."
    )


def _fsync_dir(directory: str) -> None:
    # Not every platform or file system can open or sync a directory; the rename stands anyway.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, data: bytes | str, *, make_dirs: bool = True) -> None:
    """Write ``data`` (text is UTF-8 encoded) to ``path`` atomically (see :func:`atomic_file`)."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    with atomic_file(path, make_dirs=make_dirs) as f:
        f.write(data)


def check_writable(directory: str | os.PathLike, *, what: str = "out") -> None:
    """Check that files can be written in the existing ``directory``: a probe file is created,
    written, synced and removed there.

    **Raises** UserInputError naming ``what`` when the file system refuses (e.g. /proc, /sys, a
    read-only or full disk).
    """
    directory = os.fspath(directory)
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".distil_jax-probe-", suffix=".tmp")
        try:
            os.write(fd, b"\0" * 4096)  # a full disk refuses data, not always an empty file
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as err:
        raise UserInputError(
            f"{what}: cannot write in {directory} ({err.strerror or err}); choose a writable "
            "location."
        ) from None


@contextlib.contextmanager
def output_lock(path: str | os.PathLike, *, what: str = "out") -> Iterator[str]:
    """Hold the lock file ``<path>.lock`` beside the output ``path`` for the block: one writer
    per output.

    The lock is an exclusive, non-blocking ``fcntl.flock``; the file holds the holder's pid and
    is removed at the end. The system releases the lock when its holder dies, so a lock file
    left by a killed run does not block the next. Yields the lock file's path.

    **Raises** UserInputError naming ``what`` and the holder's pid when another run holds the
    lock, or when the lock file cannot be created.
    """
    lock_path = os.fspath(path) + ".lock"
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise UserInputError(
                f"{what}: cannot create the lock file {lock_path} ({err.strerror})."
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = _lock_holder(fd)
            os.close(fd)
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise UserInputError(f"{what}: cannot lock {lock_path} ({err.strerror}).") from None
            raise UserInputError(
                f"{what} {os.fspath(path)} is being written by another run ({holder}; lock "
                f"file {lock_path}): wait for it to end, or write elsewhere."
            ) from None
        # The previous holder removes the file before it lets go: if it did so between our open
        # and our lock, ours is a file no other run can see, and we take the current one.
        try:
            if os.path.samestat(os.fstat(fd), os.stat(lock_path)):
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lock_path
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock_path)
        os.close(fd)


def _lock_holder(fd: int) -> str:
    """``"pid N"`` from a lock file, or words saying it is not known yet."""
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdigit() else "pid not yet recorded"


def check_output_file(
    path: str | os.PathLike,
    *,
    what: str = "out",
    force: bool = False,
    protect: tuple[str | os.PathLike, ...] = (),
    force_word: str = "force=True",
) -> None:
    """Check, before any work, that ``path`` can be written as a new file.

    Refused (ValueError / FileExistsError / FileNotFoundError, naming ``what``): an empty file
    name or one ending in a separator, a name longer than the file system allows, an existing
    directory, a missing parent directory, a directory where files cannot be written
    (UserInputError, :func:`check_writable`), an existing file unless
    ``force`` (the refusal says ``force_word``), and — even with ``force`` — any of the
    ``protect`` paths (inputs of the run) or a
    file of a saved policy (``X.eqx`` or ``X.json`` with its partner beside it).
    """
    p = os.fspath(path)
    base = os.path.basename(p)
    if not p or not base or base in (".", ".."):
        raise ValueError(f"{what} must name a file; got {p!r}.")
    directory = os.path.dirname(os.path.abspath(p))
    try:
        name_max = os.pathconf(directory if os.path.isdir(directory) else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    if len(base.encode()) > name_max:
        raise ValueError(f"{what}: the file name is longer than {name_max} bytes.")
    if os.path.isdir(p):
        raise ValueError(f"{what} {p} is a directory; give a file name.")
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{what}: output directory {directory} does not exist.")
    real = os.path.realpath(p)
    for q in protect:
        if os.path.realpath(os.fspath(q)) == real:
            raise ValueError(f"{what} {p} is an input of this run; write the output elsewhere.")
    stem, ext = os.path.splitext(p)
    partner = {".eqx": ".json", ".json": ".eqx"}.get(ext)
    if partner and os.path.exists(p) and os.path.exists(stem + partner):
        raise FileExistsError(f"{what} {p} is part of a saved policy; it is never overwritten.")
    if os.path.exists(p) and not force:
        raise FileExistsError(f"refusing to overwrite the existing file {p}; pass {force_word}.")
    check_writable(directory, what=what)


def check_output_dir(path: str | os.PathLike, *, what: str = "out") -> None:
    """Check, before any work, that the directory ``path`` exists or can be made: neither it nor
    the nearest existing path on the way to it is a file, and files can be written there
    (:func:`check_writable`); UserInputError naming ``what``."""
    p = os.path.abspath(os.fspath(path))
    if os.path.exists(p) and not os.path.isdir(p):
        raise UserInputError(f"{what} {os.fspath(path)} exists and is not a directory.")
    q = p
    while not os.path.exists(q) and os.path.dirname(q) != q:
        q = os.path.dirname(q)
    if not os.path.isdir(q):
        raise UserInputError(
            f"{what} {os.fspath(path)} cannot be made: {q} is a file, not a directory."
        )
    check_writable(q, what=what)
