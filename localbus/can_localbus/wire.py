"""The frame on the wire: one datagram per CAN frame, a fixed 16-byte header, then the data bytes.

====== ==== ==========================================================================================
offset size field
====== ==== ==========================================================================================
0      1    format, :data:`FORMAT` (``0x4C``, "L": version 1 of this layout)
1      1    flags: bit 0 extended (29-bit) id, 1 remote frame, 2 error frame, 3 CAN FD, 4 bit-rate switch
            (BRS), 5 error state indicator (ESI), 7 the sender's own copy (``receive_own_messages``)
2      1    DLC as python-can counts it: the number of data bytes (0..64); a remote frame's requested length
3      1    reserved, 0
4      4    arbitration id, unsigned, big-endian (network order: what a classic BPF ``ld [4]`` reads)
8      8    time stamp, IEEE 754 float64, big-endian: the sender's ``time.time()`` when it sent the frame
16     n    data, n = 0..64 bytes (the datagram's length gives n)
====== ==== ==========================================================================================

A frame of a bus that models wire time (``bitrate=``) has the format :data:`TIMED` (``0x4D``, "M":
version 2) and 4 more header bytes: at 16, the frame's sequence number on the channel, unsigned 32-bit
big-endian (:mod:`.schedule`: when it ends on the bus), then the data at 20.

A receiver checks every field before anything else sees the frame (:func:`unpack_frame`, the fields as
they are: the bus's raw API; :func:`unpack`, a ``can.Message`` of them): format, flags (bit 6
clear; no remote error frame, no remote or BRS/ESI frame without CAN FD...), reserved byte 0, the id within
its 11 or 29 bits, DLC and length as python-can's ``Message(check=True)`` wants them, and a time stamp
that is a number of seconds from 0 to 2**32 (no NaN, no infinity, nothing negative: python-can's log
writers fail on them).  A datagram failing any of them is no frame: ValueError, and the bus drops and
counts it.  :func:`pack_frame` (and :func:`pack`, of a ``can.Message``) refuses, with the same rules,
what a receiver would drop.

Membership datagrams (to a member's control socket, never to its data socket) are two bytes,
:data:`FORMAT` and :data:`HELLO` or :data:`BYE`, followed by the sender's member name: a hint that the
membership changed, nothing more (the receiver reads the members from the kernel, :mod:`.members`).
"""

from __future__ import annotations

import struct
from typing import NamedTuple, Optional

import can

FORMAT = 0x4C
TIMED = 0x4D  # the same, with a 4-byte sequence number after the time stamp
HEADER = struct.Struct("!BBBBId")
_SEQ = struct.Struct("!I")
HEADER_SIZE = HEADER.size  # 16
_pack, _unpack_from = HEADER.pack, HEADER.unpack_from
MAX_DATA = 64
MAX_DATAGRAM = HEADER_SIZE + 4 + MAX_DATA  # a TIMED one
ID_OFFSET = 4  # of the arbitration id (kernel filters load it here)
FLAGS_OFFSET = 1

EXTENDED, REMOTE, ERROR, FD, BRS, ESI, OWN = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x80


class Flags(NamedTuple):
    """The flags byte's bits, by name (:data:`FLAGS`): what ``LocalBus.send_frame`` takes and ``recv_frame`` gives."""

    extended: int
    remote: int
    error: int
    fd: int
    brs: int
    esi: int
    own: int


FLAGS = Flags(EXTENDED, REMOTE, ERROR, FD, BRS, ESI, OWN)
STANDARD_ID_MAX, EXTENDED_ID_MAX = 0x7FF, 0x1FFFFFFF  # 11-bit and 29-bit identifiers
CLASSIC_MAX_DATA = 8
TIMESTAMP_MAX = 2.0 ** 32  # [s] since 1970: a valid time stamp is 0 <= t < this (year 2106)

HELLO, BYE = 1, 2
# What an overrun member gets when it has room again, as SocketCAN reports a receive overflow
# (<linux/can/error.h>: CAN_ERR_CRTL in the id, CAN_ERR_CRTL_RX_OVERFLOW in data[1]).
CAN_ERR_CRTL, CAN_ERR_CRTL_RX_OVERFLOW = 0x004, 0x01
RX_OVERFLOW = can.Message(is_error_frame=True, arbitration_id=CAN_ERR_CRTL, is_extended_id=False, dlc=8,
                          data=bytes((0, CAN_ERR_CRTL_RX_OVERFLOW, 0, 0, 0, 0, 0, 0)))


def flags_of(msg: can.Message) -> int:
    """The flags byte of ``msg`` (bit 7, the own copy, clear)."""
    return ((EXTENDED if msg.is_extended_id else 0) | (REMOTE if msg.is_remote_frame else 0)
            | (ERROR if msg.is_error_frame else 0) | (FD if msg.is_fd else 0) | (BRS if msg.bitrate_switch else 0)
            | (ESI if msg.error_state_indicator else 0))


def pack(msg: can.Message, timestamp: float, seq: int = 0) -> bytes:
    """The datagram of ``msg`` stamped ``timestamp`` (:func:`pack_frame`)."""
    return pack_frame(msg.arbitration_id, flags_of(msg), msg.dlc, msg.data if msg.data is not None else b"",
                      timestamp, seq)


def pack_frame(arbitration_id: int, flags: int, dlc: int, data: bytes, timestamp: float, seq: int = 0) -> bytes:
    """The datagram of a frame of these fields stamped ``timestamp`` (with ``seq``: format :data:`TIMED`, that
    sequence number); ValueError for a frame no CAN bus can carry (the rules :func:`unpack_frame` checks).

    :param arbitration_id: the identifier
    :param flags: the flags byte (bit 7, the own copy, clear: it is the receiver's to set)
    :param dlc: the DLC as python-can counts it (``len(data)``, or a remote frame's requested length)
    :param data: the data bytes
    :param timestamp: the time stamp [s since 1970]
    :param seq: the frame's sequence number on a channel with wire time, 0 for none
    :returns: the datagram
    """
    if isinstance(flags, bool) or not isinstance(flags, int) or not 0 <= flags < OWN:
        raise ValueError(f"flags {flags!r}: an int of bits 0..5 ({', '.join(Flags._fields[:6])})")
    n = len(data)
    rules = _DECODED[flags]
    if (rules is None or not 0 <= arbitration_id <= rules[7] or not 0 <= dlc <= rules[8] or n > rules[8]
            or (dlc != n and (n or not rules[1])) or not 0.0 <= timestamp < TIMESTAMP_MAX):
        raise ValueError(_problem(flags, dlc, 0, arbitration_id, timestamp, n))
    if seq:
        return _pack(TIMED, flags, dlc, 0, arbitration_id, timestamp) + _SEQ.pack(seq & 0xFFFFFFFF) + data
    head = _pack(FORMAT, flags, dlc, 0, arbitration_id, timestamp)
    return head + data if n else head


def _rules(f: int) -> Optional[tuple]:
    """What the flags byte ``f`` decodes to, with its limits: (is_extended_id, is_remote_frame, is_error_frame,
    is_fd, bitrate_switch, error_state_indicator, is_rx, highest id, most data bytes or DLC); None if no
    frame has these flags."""
    ext, remote, error, fd, brs, esi = (bool(f & b) for b in (EXTENDED, REMOTE, ERROR, FD, BRS, ESI))
    if f & 0x40 or (remote and (error or fd)) or ((brs or esi) and not fd):
        return None
    return (ext, remote, error, fd, brs, esi, not f & OWN, EXTENDED_ID_MAX if ext else STANDARD_ID_MAX,
            MAX_DATA if fd else CLASSIC_MAX_DATA)


_DECODED = tuple(_rules(f) for f in range(256))  # flags byte -> _rules(flags), decoded once


def _problem(flags: int, dlc: int, reserved: int, arbitration_id: int, timestamp: float, n: int) -> str:
    """What is wrong with a frame of these fields ("" if nothing)."""
    rules = _DECODED[flags & ~OWN]
    if rules is None:
        return (f"flags 0x{flags:02X}: bit 6 set, a remote frame that is an error or CAN FD frame, or BRS/ESI "
                f"without CAN FD")
    ext, remote, _, fd, _, _, _, id_max, most = rules
    if not 0 <= arbitration_id <= id_max:
        return f"arbitration id 0x{arbitration_id:X} does not fit a {'29' if ext else '11'}-bit identifier"
    if n > most or not 0 <= dlc <= most:
        return (f"{'a CAN FD' if fd else 'a classic CAN'} frame carries at most {most} data bytes, got {n} "
                f"(dlc {dlc})")
    if dlc != n and not (remote and n == 0):
        return f"dlc {dlc} with {n} data bytes ({'a remote frame has none' if remote else 'they must match'})"
    if reserved:
        return f"reserved byte {reserved} (must be 0)"
    if not 0.0 <= timestamp < TIMESTAMP_MAX:
        return f"time stamp {timestamp!r} (must be seconds from 0 to 2**32)"
    return ""


def unpack(datagram: bytes, channel: str) -> can.Message:
    """The message of a datagram (``is_rx`` unless it is the receiver's own copy), every field checked
    (module doc); ValueError naming the field if the datagram is not a valid frame of this format."""
    return message(unpack_frame(datagram), channel)


def unpack_frame(datagram: bytes) -> tuple[int, int, int, bytes, float]:
    """The frame of a datagram as its fields, every field checked (module doc).

    :param datagram: the datagram
    :returns: ``(arbitration_id, flags, dlc, data, timestamp)``: the flags byte as the datagram carries it
        (:data:`FLAGS`), the DLC as python-can counts it
    :raises ValueError: naming the field, if the datagram is not a valid frame of this format
    """
    size = HEADER_SIZE
    if datagram[:1] == b"M":  # TIMED: the sequence number after the header
        size += 4
    n = len(datagram) - size
    if not 0 <= n <= MAX_DATA or datagram[0] != (FORMAT if size == HEADER_SIZE else TIMED):
        raise ValueError(f"not a localbus frame ({len(datagram)} bytes, first byte {datagram[:1].hex() or 'none'})")
    _, flags, dlc, reserved, arbitration_id, timestamp = _unpack_from(datagram)
    rules = _DECODED[flags]
    if (rules is None or reserved or not 0.0 <= timestamp < TIMESTAMP_MAX or arbitration_id > rules[7]
            or dlc > rules[8] or (dlc != n and (n or not rules[1]))):
        raise ValueError(f"not a valid localbus frame: {_problem(flags, dlc, reserved, arbitration_id, timestamp, n)}")
    return arbitration_id, flags, dlc, datagram[size:], timestamp


def message(frame: tuple[int, int, int, bytes, float], channel: str) -> can.Message:
    """The ``can.Message`` of a frame's fields (:func:`unpack_frame`; ``is_rx`` unless it is the own copy).

    :param frame: ``(arbitration_id, flags, dlc, data, timestamp)``, valid
    :param channel: the channel, the message's ``channel``
    :returns: the message
    """
    arbitration_id, flags, dlc, data, timestamp = frame
    ext, remote, error, fd, brs, esi, rx = _DECODED[flags][:7]
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=ext, is_remote_frame=remote,
                       is_error_frame=error, channel=channel, dlc=dlc, data=data, is_fd=fd,
                       bitrate_switch=brs, error_state_indicator=esi, is_rx=rx)


def sequence(datagram: bytes) -> int:
    """A :data:`TIMED` datagram's sequence number (checked by :func:`unpack` first); 0 for :data:`FORMAT`."""
    return _SEQ.unpack_from(datagram, HEADER_SIZE)[0] if datagram[0] == TIMED else 0


def own_copy(datagram: bytes) -> bytes:
    """The same frame marked as the sender's own copy (received with ``is_rx = False``)."""
    return datagram[:FLAGS_OFFSET] + bytes((datagram[FLAGS_OFFSET] | OWN,)) + datagram[FLAGS_OFFSET + 1:]


def membership(kind: int, member: str) -> bytes:
    return bytes((FORMAT, kind)) + member.encode("ascii")
