"""Atomic file writes: every file the package produces is written to a temporary file beside its
target and renamed into place, so an interrupted or failed write never leaves a partial file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import BinaryIO

from .errors import UserInputError

__all__ = ["atomic_file", "atomic_write", "check_output_file", "check_output_dir"]


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, *, make_dirs: bool = True) -> Iterator[BinaryIO]:
    """A binary file handle whose contents replace ``path`` only when the block succeeds.

    ``make_dirs``: create the parent directory; otherwise a missing one is a FileNotFoundError.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if make_dirs:
        os.makedirs(directory, exist_ok=True)
    elif not os.path.isdir(directory):
        raise FileNotFoundError(f"output directory {directory} does not exist.")
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
    directory, a missing parent directory, an existing file unless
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


def check_output_dir(path: str | os.PathLike, *, what: str = "out") -> None:
    """Check, before any work, that the directory ``path`` exists or can be made: neither it nor
    the nearest existing path on the way to it is a file (UserInputError naming ``what``)."""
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
