"""Output files written whole or not at all: a reader (or the next run) never finds half a file.

:func:`atomic` writes to ``.tmp-PID-NAME`` beside the file (:func:`temp_name`: the suffixes kept, for
python-can's log writers that choose the format by them), flushes it to the disk (``fsync``) and renames
it to ``NAME``; on any failure (a full disk, an I/O error, an interrupt) the temporary file is removed and
the final name is untouched.  A failed write is :class:`WriteError`: one line naming the file and the
reason, exit code 3 (``guarded`` in :mod:`hrg_node.cli`).  :func:`reserve` takes the room for a file that
must be written later (``hrg-run``'s summary, after nodes that may fill the disk) before it is needed.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import BinaryIO, Iterator


class WriteError(Exception):
    """An output file could not be written (``cannot write PATH: reason``); nothing of it is left."""


def temp_name(path: Path) -> Path:
    """Where :func:`atomic` writes a file before the rename.

    :param path: the final file
    :returns: ``.tmp-PID-NAME`` beside it (its suffixes kept)
    """
    return path.with_name(f".tmp-{os.getpid()}-{path.name}")


@contextlib.contextmanager
def atomic(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file to write a file's content to; it becomes the file when the block ends without error.

    :param path: the final file (its folder is made if missing)
    :returns: (as a context manager) the open temporary file
    :raises WriteError: if it cannot be written, flushed or renamed; the temporary file is removed
    """
    path = Path(path)
    tmp = temp_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _sync_dir(path.parent)
    except OSError as exc:
        _remove(tmp)
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        _remove(tmp)
        raise


def commit(tmp: Path, path: Path) -> None:
    """Flush a finished temporary file to the disk and rename it to the final name.

    For a file another library wrote to :func:`temp_name` (a bus log).

    :param tmp: the finished temporary file
    :param path: the final file
    :raises WriteError: if that fails (``tmp`` removed)
    """
    try:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _sync_dir(path.parent)
    except OSError as exc:
        discard(tmp, path, exc)


def discard(tmp: Path, path: Path, exc: OSError) -> None:
    """A file could not be written: its temporary file removed, the failure raised.

    :param tmp: the temporary file
    :param path: the final file, for the message
    :param exc: what failed
    :raises WriteError: always (``cannot write PATH: reason``)
    """
    _remove(tmp)
    raise WriteError(f"cannot write {path}: {exc.strerror or exc}") from None


@contextlib.contextmanager
def reserve(path: str | Path, size: int) -> Iterator[None]:
    """Take room on the disk now, for an :func:`atomic` write of a file within the block.

    The room is its temporary file, allocated: that write truncates it and reuses the room at once; given back
    at the end of the block if unused.

    :param path: the file to be written later
    :param size: the room [bytes]
    :raises WriteError: if the disk has not that much
    """
    path = Path(path)
    tmp = temp_name(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            os.posix_fallocate(fd, 0, size)
        finally:
            os.close(fd)
    except OSError as exc:
        discard(tmp, path, exc)
    try:
        yield
    finally:
        _remove(tmp)


def _sync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(tmp: Path) -> None:
    try:
        tmp.unlink(missing_ok=True)
    except OSError:  # the folder itself gone or unwritable: nothing more to do
        pass
