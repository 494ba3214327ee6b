"""How a node takes a contract frame as data, the same on both sides (docs/firmware.md, sections 2 and 4).

:func:`accept` is the sequence every E2E-protected frame the port returned goes through before its side
judges it: the E2E check (AUTOSAR E2E profile 5, bound to the run nonce: :meth:`hrg_wire.contract.Codec.check`,
which counts the status), whether it is new data (:meth:`hrg_wire.e2e.Receiver.fresh`), then its decoding; a
payload that does not decode is rejected and counted by the port as ``undecodable``
(:meth:`hrg_wire.port.Port.reject`).  What an accepted frame means (the controller's nonce and ``Counter``
window, the electronics' stale and replayed answers) is judged by each side, and only then is the frame
taken (:meth:`hrg_wire.e2e.Receiver.take`).
"""

from __future__ import annotations

import can

from .contract import Codec, FrameError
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
    status = codec.check(msg)
    if not codec.receiver.fresh(msg.data, status):
        return status, None
    try:
        return status, codec.decode(msg)
    except FrameError:
        port.reject(UNDECODABLE, msg, f"{_short(codec)} payload does not decode")
        return UNDECODABLE, None


def _short(codec: Codec) -> str:
    """The message's name as the rejection tells it: ``HRG_FORCER`` -> ``forcer``."""
    return codec.name.removeprefix("HRG_").lower()
