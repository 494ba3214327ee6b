"""How a node takes a contract frame as data, the same on both sides (docs/firmware.md, sections 2 and 4).

:func:`accept` is the sequence every E2E-protected frame the port returned goes through before its side
judges it: the E2E check (AUTOSAR E2E profile 5, bound to the run nonce: :meth:`hrg_wire.contract.Codec.check`,
which counts the status), whether it is new data (:meth:`hrg_wire.e2e.Receiver.fresh`), then its decoding; a
payload that does not decode is rejected and counted by the port as ``undecodable``
(:meth:`hrg_wire.port.Port.reject`).  What an accepted frame means (the controller's nonce and ``Counter``
window, the electronics' stale and replayed answers) is judged by each side, and only then is the frame
taken (:meth:`hrg_wire.e2e.Receiver.take`).

This plain-Python sequence is the reference.  A node whose cycle is compiled takes its hot frames through the
same sequence compiled, on the frame's bytes (:func:`compile_accept`, :class:`hrg_wire.compiled.Unpacker`: the
same verdicts, counts and values, the E2E header's signals not decoded).
"""

from __future__ import annotations

import can

from typing import Iterable

from .contract import E2E_SIGNALS, Codec, FrameError
from .port import Port

UNDECODABLE = "undecodable"  # the port's kind (hrg_wire.port.RX_KINDS) for a payload that does not decode


def accept(port: Port, codec: Codec, msg: can.Message) -> tuple[str, dict[str, float] | None]:
    """One received frame through the E2E check, the freshness check and decoding.

    :param port: the port that returned the frame (it counts an undecodable payload)
    :param codec: the frame's codec, as :meth:`hrg_wire.port.Port.recv` returned it
    :param msg: the frame
    :returns: its E2E status (:data:`hrg_wire.e2e.STATUSES`) and its physical values, or None in their place
        where it is no new data; ``(UNDECODABLE, None)`` where it was new data whose payload does not decode
        (the port counted it)
    """
    compiled = port.unpackers.get(codec.name)
    if compiled is not None:
        return compiled.accept(port, msg)
    status = codec.check(msg)
    if not codec.receiver.fresh(msg.data, status):
        return status, None
    try:
        return status, codec.decode(msg)
    except FrameError:
        port.reject(UNDECODABLE, msg, f"{_short(codec)} payload does not decode")
        return UNDECODABLE, None


def compile_accept(port: Port, codecs: Iterable[Codec]) -> list[str]:
    """Take the frames of ``codecs`` that ``port`` returns through the compiled sequence from now on (:func:`accept`
    then decodes every signal but the E2E header), where numba is importable and a codec's layout allows
    (:meth:`hrg_wire.compiled.Unpacker.of`); compiled (or loaded from numba's cache) here where
    :func:`hrg_wire.compiled.warm_accept` has not run in this process before.

    :param port: the node's port
    :param codecs: the codecs of the frames it receives every cycle
    :returns: the names of the messages taken compiled
    """
    from . import compiled
    if not compiled.AVAILABLE:
        return []
    compiled.warm_accept()
    for codec in codecs:
        unpacker = compiled.Unpacker.of(codec, [s.name for s in codec.message.signals if s.name not in E2E_SIGNALS])
        if unpacker is not None:
            port.unpackers[codec.name] = unpacker
    return list(port.unpackers)


def _short(codec: Codec) -> str:
    """The message's name as the rejection tells it: ``HRG_FORCER`` -> ``forcer``."""
    return codec.name.removeprefix("HRG_").lower()
