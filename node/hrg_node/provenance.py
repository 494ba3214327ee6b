"""Where a result came from: the ``provenance`` block of every JSON result, and ``--version``.

:func:`stamp` is called by the one JSON writer (:func:`hrg_node.cli.write_json`), so every result file
(``summary.json``, ``emulator.json``, ``controller.json``, ``conformance.json``, ``latency.json``,
``replay.json``, a campaign's ``summary.json``, ...) carries::

    "provenance": {"package": "hrg-hil", "version": "0.1.0", "git_commit": "1cfd433..." | null,
                   "git_dirty": false | null, "utc": "2026-12-24T16:40:00Z", "host": "...",
                   "python": "3.12.3", "python_can": "4.5.0", "cantools": "40.2.0", "numpy": "2.1.0",
                   "load_avg": [1.02, 0.87, 0.66], "cpus": 2}

``git_commit`` is the checked-out commit of the source tree when the package runs from a git checkout
(an editable install), else null; ``git_dirty`` says whether tracked files differ from it.  ``load_avg``
is the host's 1, 5 and 15 minute load average when the result was written.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import platform
import socket
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGE = "hrg-hil"
KEY = "provenance"
LIBRARIES = {"python_can": "python-can", "cantools": "cantools", "numpy": "numpy"}
GIT_TIMEOUT_S = 5.0


def version() -> str:
    """The installed package's version.

    :returns: its version, or "unknown" for a source tree that is not installed
    """
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        return "unknown"


def version_line(prog: str) -> str:
    """What ``prog --version`` prints: program, package version and the git commit when known.

    :param prog: the program's name
    :returns: the line
    """
    commit, dirty = git_commit()
    where = f", git {commit[:12]}{' (modified)' if dirty else ''}" if commit else ""
    return f"{prog} ({PACKAGE} {version()}{where}; Python {platform.python_version()})"


def add_version_argument(parser: argparse.ArgumentParser, prog: str) -> None:
    """Add ``--version``: print :func:`version_line` and exit 0 (the git look-up only when asked).

    :param parser: the program's parser
    :param prog: the program's name
    """
    class Version(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            print(version_line(prog))
            parser.exit()
    parser.add_argument("--version", action=Version, nargs=0, help="print the version (package, git commit) "
                        "and exit")


@functools.lru_cache(maxsize=1)
def git_commit() -> tuple[str | None, bool | None]:
    """The commit of the source tree if it is a git checkout; never raises.

    :returns: (commit, dirty), or (None, None) for an installed package or where git fails
    """
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists() or not (root / "pyproject.toml").exists():
        return None, None  # an installed package: no checkout of its own (never a repository around it)
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=GIT_TIMEOUT_S)
        if head.returncode != 0:
            return None, None
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=GIT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return None, None
    return head.stdout.strip(), (bool(status.stdout.strip()) if status.returncode == 0 else None)


@functools.lru_cache(maxsize=1)
def _static() -> dict[str, Any]:
    commit, dirty = git_commit()
    out: dict[str, Any] = {"package": PACKAGE, "version": version(), "git_commit": commit, "git_dirty": dirty}
    out["host"] = socket.gethostname()
    out["python"] = platform.python_version()
    for key, dist in LIBRARIES.items():
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    return out


def load_avg() -> list[float] | None:
    """The host's 1, 5 and 15 minute load averages.

    :returns: the three, rounded to 0.01, or None where the OS has none
    """
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def current() -> dict[str, Any]:
    """The provenance block as of now.

    :returns: package, version, git commit, host, library versions, UTC time, load average, CPUs
    """
    utc = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return {**_static(), "utc": utc, "load_avg": load_avg(), "cpus": os.cpu_count()}


def stamp(obj: Any) -> Any:
    """A result with its provenance block.

    :param obj: what is to be written
    :returns: ``obj`` with a ``provenance`` block if it is a result (a dict without one); anything else as it is
    """
    if isinstance(obj, dict) and KEY not in obj:
        return {**obj, KEY: current()}
    return obj
