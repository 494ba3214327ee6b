"""The figures of README.md that a deterministic run gives, between the markers of the command writing them.

A block is ``BEGIN\n...\nEND`` with BEGIN and END HTML comments that name the command (``scripts/robustness``,
``scripts/budget``); the command puts what it measured there, and a test compares the block with a rerun.
"""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"  # the checkout's (the scripts run in one)


def _pattern(begin: str, end: str) -> re.Pattern:
    return re.compile(re.escape(begin) + r"\n?(.*?)\n?" + re.escape(end), re.S)


def read_between(path: Path, begin: str, end: str) -> str:
    """The text between two markers.

    :param path: the markdown file
    :param begin: the opening marker
    :param end: the closing marker
    :returns: the text between them, without the newlines next to the markers
    :raises ValueError: if ``path`` does not have the markers
    """
    m = _pattern(begin, end).search(path.read_text())
    if m is None:
        raise ValueError(f"{path} has no markers {begin} ... {end}")
    return m.group(1)


def write_between(path: Path, begin: str, end: str, text: str) -> None:
    """Put ``text`` between two markers of a file, in place of what was there.

    :param path: the markdown file
    :param begin: the opening marker
    :param end: the closing marker
    :param text: the new block, without the markers
    :raises ValueError: if ``path`` does not have the markers
    """
    old = path.read_text()
    pattern = _pattern(begin, end)
    if not pattern.search(old):
        raise ValueError(f"{path} has no markers {begin} ... {end}")
    path.write_text(pattern.sub(lambda _: f"{begin}\n{text}\n{end}", old, count=1))
