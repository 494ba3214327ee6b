"""A recorded bus log read back as control cycles: any log python-can reads (the project's ``--log``
files, ``candump -L`` output as ``.log``, ``python -m can.logger`` output: ``.blf``, ``.asc``, ``.csv``,
``.trc``, ``.mf4``, ...), matched to the contract by id and length, direction not needed (a candump log
has none).

The run nonce of each frame's CRC (docs/firmware.md, section 2) is that of the HRG_STATUS frames before it
(CRC right), so a log of several runs reads each with its own.  Pickoff frames are taken in log order: the
cycle k of each is its ``Counter`` unwrapped (a step ahead, by less than half the counter's range, moves k on;
a repeat, a lock-step re-send, is the same cycle; a step back is an old or replayed frame, skipped); the
first frame with a right CRC is the cycle's sample.  A forcer frame answers the latest cycle whose
``Counter`` it echoes; the first one with a right CRC is the cycle's answer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can

from hrg_wire.contract import Codec, Contract, FrameError

from .preflight import OutputError


@dataclass
class Recording:
    """A log's frames in log order and its cycles: cycle -> (frame, values) of the sample and the answer."""

    frames: list[can.Message]
    samples: dict[int, tuple[can.Message, dict[str, float]]] = field(default_factory=dict)
    answers: dict[int, tuple[can.Message, dict[str, float]]] = field(default_factory=dict)
    sample_of: dict[int, int] = field(default_factory=dict)   # index in frames of a pickoff -> its cycle
    nonce: int | None = None   # the run nonce of the first run in the log (None: no status frame)


def read_log(path: str | Path) -> list[can.Message]:
    """Every frame of a log python-can reads.

    :param path: the log (any format ``can.LogReader`` reads)
    :returns: its frames, in log order
    :raises OutputError: one line, for a log that cannot be read (unknown suffix, missing file, cut or
        foreign content)
    """
    try:
        with can.LogReader(str(path)) as reader:
            return list(reader)
    except Exception as exc:  # noqa: BLE001 -- unknown suffix, missing file, cut or foreign content
        text = str(exc).strip().splitlines()
        raise OutputError(f"{path}: cannot read the log ({text[0] if text else type(exc).__name__})") from None


def _is(msg: can.Message, codec: Codec) -> bool:
    return (msg.arbitration_id == codec.frame_id and msg.is_extended_id == codec.message.is_extended_frame
            and not msg.is_error_frame and not msg.is_remote_frame and len(msg.data) == codec.message.length)


def _values(msg: can.Message, codec: Codec, nonce: int | None = None) -> dict[str, float] | None:
    if not codec.crc_ok(msg.data, nonce):
        return None
    try:
        return codec.decode(msg)
    except FrameError:
        return None


def cycles(frames: list[can.Message], contract: Contract) -> Recording:
    """The control cycles of a log's frames (see the module's doc).

    :param frames: the frames, in log order (:func:`read_log`)
    :param contract: the DBC contract the frames are matched to, by id and length
    :returns: the frames and, per cycle, the sample and the answer
    """
    pick, forcer, status = contract.pickoff, contract.forcer, contract.status
    mod, echo_mod = pick.modulo("Counter"), forcer.modulo("CounterEcho")
    rec = Recording(frames)
    k, last, nonce = -1, None, None
    for i, msg in enumerate(frames):
        if _is(msg, status):
            v = _values(msg, status)
            if v is not None:
                nonce = int(v["RunNonce"])
                if rec.nonce is None:
                    rec.nonce = nonce
        elif _is(msg, pick):
            v = _values(msg, pick, nonce)
            if v is None:
                continue
            c = int(v["Counter"])
            step = c if last is None else (c - last) % mod   # the first frame's cycle: its Counter
            if last is not None and step >= mod // 2:
                continue
            k, last = k + step + (last is None), c
            rec.sample_of[i] = k
            rec.samples.setdefault(k, (msg, v))
        elif _is(msg, forcer) and k >= 0:
            v = _values(msg, forcer, nonce)
            if v is None:
                continue
            j = k - (k - int(v["CounterEcho"])) % echo_mod
            if j >= 0:
                rec.answers.setdefault(j, (msg, v))
    return rec
