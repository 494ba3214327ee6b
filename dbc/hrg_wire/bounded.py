"""Reading an input file whole, bounded: the one way every program of the rig reads a file the user names
(scenario, campaign spec, DBC), so that no input can make it read for ever or without limit."""

from __future__ import annotations

import os
import stat
from pathlib import Path

MAX_INPUT_BYTES = 1 << 20  # 1 MiB: the bundled DBC is ~10 kB, the largest example scenario ~3 kB


def read_bounded(path: str | Path, what: str, error: type[Exception], limit: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of a regular file of bounded size; no more than ``limit`` + 1 bytes are ever read.

    :param path: the file
    :param what: what the file should be, for the message ("scenario file", "DBC file")
    :param error: the exception class of the caller's one-line errors
    :param limit: the largest size taken [bytes]
    :returns: the file's bytes
    :raises error: with one line naming the file and ``what`` it should have been, for anything else: a
        missing file, a folder, a device such as ``/dev/zero``, a FIFO, a larger file
    """
    try:
        # O_NONBLOCK: opening a FIFO does not wait for a writer (a regular file ignores the flag)
        with open(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            if not stat.S_ISREG(mode):
                kind = "a folder" if stat.S_ISDIR(mode) else "not a regular file (a device, FIFO or socket)"
                raise error(f"{path}: {kind}; expected a {what}")
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: a folder; expected a {what}") from None
    except OSError as exc:
        raise error(f"{path}: {exc.strerror or type(exc).__name__}") from None
    if len(data) > limit:
        raise error(f"{path}: larger than {limit // 1024} KiB; not a {what}")
    return data
