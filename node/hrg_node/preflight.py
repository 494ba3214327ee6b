"""Checks of output paths and bus logs before anything runs: a bad path is one line, not a lost run.

Every check here leaves nothing behind in the user's tree: writability is tried with a temporary entry
that is removed at once, and a log format is tried by opening python-can's writer in a private temporary
folder.  Errors are :class:`hrg_node.bus.BusError` (log) or :class:`OutputError` (paths), one line each,
naming the option.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import can

from .bus import BusError
from .logwriters import raw_writer


class OutputError(Exception):
    """An output path that cannot be written; the message is one line naming the option."""


def _nearest_existing(path: Path) -> Path:
    """``path`` itself or its closest ancestor that exists (the one a ``mkdir -p`` would start from)."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _try_create_dir_in(folder: Path, what: str) -> None:
    """Raise :class:`OutputError` unless a folder can be created in ``folder`` (tried, then removed)."""
    try:
        probe = tempfile.mkdtemp(prefix=".hrg-check-", dir=folder)
    except OSError as exc:
        raise OutputError(f"{what}: cannot create anything in {folder}: {_reason(exc)}") from None
    os.rmdir(probe)


def check_output_dir(path: str | Path, option: str) -> None:
    """Check that a path is, or can be made, a writable folder.

    :param path: the folder
    :param option: the option that named it, for the message
    :raises OutputError: for an existing non-folder, a path under a file, a folder (or the nearest existing
        ancestor) in which nothing can be created (``/proc``, read-only file systems, permissions)
    """
    path = Path(path)
    what = f"{option} {path}"
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what}: exists and is not a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise OutputError(f"{what}: {base} is not a folder")
    _try_create_dir_in(base, what)


def check_output_file(path: str | Path, option: str) -> None:
    """Check that a path can be written as a file.

    Not a folder, its folder exists or can be made, and a file can be created there.

    :param path: the file
    :param option: the option that named it, for the message
    :raises OutputError: one line, if it cannot
    """
    path = Path(path)
    what = f"{option} {path}"
    if path.is_dir():
        raise OutputError(f"{what}: is a folder, expected a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{what}: exists and is not writable")
    parent = path.parent
    base = _nearest_existing(parent)
    if not base.is_dir():
        raise OutputError(f"{what}: {base} is not a folder")
    if base != parent:
        _try_create_dir_in(base, what)
        return
    try:
        fd, probe = tempfile.mkstemp(prefix=".hrg-check-", dir=parent)
    except OSError as exc:
        raise OutputError(f"{what}: cannot create a file in {parent}: {_reason(exc)}") from None
    os.close(fd)
    os.unlink(probe)


def check_log(path: str | Path | None, option: str = "--log", channel: object = None,
              folder_made: bool = False) -> None:
    """Check that python-can can write a bus log under this name, for a bus on a channel.

    A known format (by extension, as ``can.Logger`` chooses it, its extra installed) that can hold a contract
    frame of that channel (the BLF format numbers channels 1..65535, by the digits a channel's name ends in:
    ``-c bench70000`` cannot be logged there), in a folder that exists (python-can's writers create none) and
    can be written.  Tried in a private temporary folder: nothing is left behind.

    :param path: the log, or None (nothing to check)
    :param option: the option that named it, for the message
    :param channel: the bus's channel (None: the writer is only opened)
    :param folder_made: the caller creates the log's folder (e.g. hrg-run's ``--out``)
    :raises BusError: one line, for a folder, a format python-can cannot write or one that cannot hold the
        channel, a log's folder that is missing (unless ``folder_made``) or cannot be written
    """
    if not path:
        return
    path = Path(path)
    if path.is_dir():
        raise BusError(f"{option} {path}: is a folder; give a file name whose extension chooses the format "
                       f"(.asc, .blf, .csv, .log, .mf4, .trc, ...)")
    tmp = tempfile.mkdtemp(prefix="hrg-log-check-")
    try:
        _try_writer(str(Path(tmp) / path.name), None, option, path)
        _try_writer(str(Path(tmp) / ("frame-" + path.name)), channel, option, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if not folder_made and not path.parent.is_dir():
        raise BusError(f"{option} {path}: folder {path.parent} does not exist (python-can's log writers create "
                       f"no folders)")
    try:
        check_output_file(path, option)
    except OutputError as exc:
        raise BusError(str(exc)) from None


def _try_writer(name: str, channel: object, option: str, path: Path) -> None:
    """Open the writer of ``name``, log one CAN FD frame of ``channel`` to it (unless None: opened only), stop
    it; a failure is one :class:`BusError` line about ``path``."""
    try:
        writer = raw_writer(name)
        if channel is not None:
            writer.on_message_received(can.Message(timestamp=time.time(), arbitration_id=0x100, is_fd=True,
                                                   bitrate_switch=True, data=bytes(64), channel=channel))
        writer.stop()
    except Exception as exc:  # unknown suffix (ValueError), missing extra (ImportError), a channel it cannot hold
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if channel is None:
            raise BusError(f"{option} {path}: {text}") from None
        raise BusError(f"{option} {path}: this format cannot log frames of channel {channel!r} ({text}; python-can "
                       f"numbers a channel by the digits its name ends in): choose another channel or format") from None
