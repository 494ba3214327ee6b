"""Output files written whole or not at all: a reader (or the next run) never finds half a file.

:func:`atomic` writes to ``.NAME.PID.tmp`` beside the file, flushes it to the disk (``fsync``) and renames
it to ``NAME``; on any failure (a full disk, an I/O error, an interrupt) the temporary file is removed and
the final name is untouched.  A failed write is :class:`WriteError`: one line naming the file and the
reason, exit code 3 (``guarded`` in :mod:`hrg_node.cli`).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import BinaryIO, Iterator


class WriteError(Exception):
    """An output file could not be written (``cannot write PATH: reason``); nothing of it is left."""


def temp_name(path: Path) -> Path:
    """Where :func:`atomic` writes ``path`` before the rename."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s content to; it becomes ``path`` when the block ends without error."""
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
