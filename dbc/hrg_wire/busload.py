"""Worst-case CAN / CAN FD frame lengths and bus load of a DBC database.

Pure computation: the only input that is not a number is the cantools
``Database`` handed to :func:`bus_load_report`; nothing here reads files or
talks to a bus.

Frame model (worst case, one frame incl. 3 bit intermission)
------------------------------------------------------------

CAN FD, ISO 11898-1:2015, clause 10.4 (frame format) and 10.5 (bit stuffing):

* arbitration phase, nominal bit rate:
  SOF(1) + ID(11) + RRS(1) + IDE(1) + FDF(1) + res(1) + BRS(1) = 17 bits
  (extended id: SOF(1) + base ID(11) + SRR(1) + IDE(1) + ID ext(18) + RRS(1)
  + FDF(1) + res(1) + BRS(1) = 36 bits);
* data phase, data bit rate when BRS is set:
  ESI(1) + DLC(4) + data(8 * payload) + stuff count(4: 3 Gray + parity)
  + CRC(17 for payload <= 16 bytes, 21 above)
  + fixed stuff bits in the CRC field (one before the stuff count and one
  after every 4 bits: 6 for CRC17, 7 for CRC21);
* trailer, nominal bit rate: CRC delimiter(1) + ACK slot(1) + ACK delimiter(1)
  + EOF(7) + intermission(3) = 13 bits.

Dynamic stuffing applies from SOF to the end of the data field
(n = n_arb + 5 + 8 * payload bits); its worst case is floor((n - 1) / 4) stuff
bits (the first stuff bit after 5 equal bits, then one after every 4 bits when
each stuff bit starts a new run). floor((n_arb - 1) / 4) of them fall in the
arbitration phase (4 for a standard id, 8 for an extended id), the rest in the
data phase.  Without BRS every bit is sent at the nominal rate.

    bits_nominal = n_arb + floor((n_arb - 1) / 4) + 13
    bits_data    = 5 + 8 p + [floor((n - 1) / 4) - floor((n_arb - 1) / 4)]
                   + 4 + CRC + fixed_stuff

Classical CAN (fd=False, payload <= 8), the textbook formula of
R. I. Davis, A. Burns, R. J. Bril, J. J. Lukkien, "Controller Area Network
(CAN) schedulability analysis: Refuted, revisited and revised", Real-Time
Systems 35 (2007), eq. (1) (after K. Tindell, A. Burns, A. Wellings 1995):

    bits = g + 8 s + 13 + floor((g + 8 s - 1) / 4)

with g = 34 (standard id) or 54 (extended id) bits of header and CRC subject
to stuffing and 13 bits of CRC delimiter, ACK, EOF and 3 bit intermission.
All bits are at the nominal rate; an 8-byte standard frame is 135 bits,
an 8-byte extended frame 160 bits.

Bus load of a message = worst-case frame time / cycle time (a fraction), the
total load the sum over all cyclic messages.
"""

from __future__ import annotations

from typing import Any, Mapping

__all__ = [
    "FD_LENGTHS",
    "frame_bits",
    "frame_time_s",
    "bus_load_report",
    "format_report",
    "message_cycle_us",
]

#: Payload lengths a CAN FD frame can carry (DLC 0..15).
FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

# Trailer at the nominal rate: CRC delimiter, ACK slot, ACK delimiter, EOF(7),
# intermission(3).
_TRAILER_BITS = 1 + 1 + 1 + 7 + 3


def _stuff_worst(n: int) -> int:
    """Worst-case dynamic stuff bits in ``n`` bits subject to stuffing."""
    return (n - 1) // 4 if n > 0 else 0


def frame_bits(
    payload_bytes: int,
    *,
    fd: bool = True,
    extended_id: bool = False,
    brs: bool = True,
) -> tuple[int, int]:
    """Worst-case bits of one frame, stuffing and the 3-bit intermission included.

    CAN FD (ISO 11898-1:2015), ``p`` = payload bytes, standard id:

    * ``n_arb = 17`` (SOF, ID 11, RRS, IDE, FDF, res, BRS); extended id
      ``n_arb = 36`` (SOF, ID 11, SRR, IDE, ID 18, RRS, FDF, res, BRS);
    * ``n = n_arb + 5 + 8 p`` bits subject to dynamic stuffing (SOF to the
      end of the data field, ESI and DLC included), worst case
      ``floor((n - 1) / 4)`` stuff bits, of which ``floor((n_arb - 1) / 4)``
      in the arbitration phase;
    * CRC field: stuff count 4 + CRC 17 (p <= 16) or 21 (p > 16) + fixed
      stuff bits 6 or 7;
    * trailer 13 bits at the nominal rate (CRC delimiter, ACK slot,
      ACK delimiter, EOF 7, intermission 3).

    ``bits_nominal = n_arb + floor((n_arb-1)/4) + 13``,
    ``bits_data = 5 + 8p + floor((n-1)/4) - floor((n_arb-1)/4) + 4 + CRC + fixed``.

    Classical CAN (``fd=False``, p <= 8; Davis et al., Real-Time Systems 35,
    2007, eq. 1): ``g + 8p + 13 + floor((g + 8p - 1)/4)``, g = 34 (standard)
    or 54 (extended); 135 bits for 8 bytes with an 11-bit id.

    :param payload_bytes: the data length [bytes]
    :param fd: a CAN FD frame (else classical CAN)
    :param extended_id: a 29-bit id (else 11-bit)
    :param brs: CAN FD with bit-rate switch
    :returns: ``(bits_nominal, bits_data)``: the bits sent at the nominal (arbitration) rate and those sent at
        the data rate; ``bits_data`` is 0 for classical CAN and for CAN FD without bit-rate switch
    :raises ValueError: for a length the frame type cannot carry
    """
    if isinstance(payload_bytes, bool) or not isinstance(payload_bytes, int):
        raise ValueError(
            f"payload_bytes must be an int, got {type(payload_bytes).__name__}"
        )

    if not fd:
        if not 0 <= payload_bytes <= 8:
            raise ValueError(
                f"invalid classical CAN payload length {payload_bytes} bytes: "
                "must be 0..8"
            )
        g = 54 if extended_id else 34
        stuffed = g + 8 * payload_bytes
        return stuffed + _TRAILER_BITS + _stuff_worst(stuffed), 0

    if payload_bytes not in FD_LENGTHS:
        raise ValueError(
            f"invalid CAN FD payload length {payload_bytes} bytes: must be one of "
            + ", ".join(str(n) for n in FD_LENGTHS)
        )

    # Arbitration phase (nominal rate), up to and including BRS.
    if extended_id:  # SOF, base ID, SRR, IDE, ID ext, RRS, FDF, res, BRS
        n_arb = 1 + 11 + 1 + 1 + 18 + 1 + 1 + 1 + 1
    else:  # SOF, ID, RRS, IDE, FDF, res, BRS
        n_arb = 1 + 11 + 1 + 1 + 1 + 1 + 1
    # Control after BRS (ESI, DLC) and data field (data rate when BRS).
    n_ctrl_data = 1 + 4 + 8 * payload_bytes
    stuff_total = _stuff_worst(n_arb + n_ctrl_data)
    stuff_arb = _stuff_worst(n_arb)
    stuff_data = stuff_total - stuff_arb

    if payload_bytes <= 16:
        crc, fixed_stuff = 17, 6
    else:
        crc, fixed_stuff = 21, 7
    crc_field = 4 + crc + fixed_stuff  # stuff count + CRC + fixed stuff bits

    nominal = n_arb + stuff_arb + _TRAILER_BITS
    data = n_ctrl_data + stuff_data + crc_field
    if not brs:
        return nominal + data, 0
    return nominal, data


def frame_time_s(
    payload_bytes: int,
    nominal_bitrate: float,
    data_bitrate: float,
    **kw: Any,
) -> float:
    """Worst-case duration of one frame, the 3-bit intermission included.

    :param payload_bytes: the data length [bytes]
    :param nominal_bitrate: the arbitration phase's bit rate [bit/s]
    :param data_bitrate: the data phase's bit rate [bit/s], used only for the bits of the data phase
    :param kw: passed on to :func:`frame_bits` (``fd``, ``extended_id``, ``brs``)
    :returns: the frame's time [s]
    :raises ValueError: for a bit rate that is not > 0, or a length the frame type cannot carry
    """
    if not nominal_bitrate or nominal_bitrate <= 0:
        raise ValueError(f"nominal_bitrate must be > 0, got {nominal_bitrate!r}")
    bits_nominal, bits_data = frame_bits(payload_bytes, **kw)
    t = bits_nominal / nominal_bitrate
    if bits_data:
        if not data_bitrate or data_bitrate <= 0:
            raise ValueError(f"data_bitrate must be > 0, got {data_bitrate!r}")
        t += bits_data / data_bitrate
    return t


def _attr(attributes: Mapping[str, Any] | None, name: str) -> Any:
    """Value of a cantools DBC attribute, or None if not set."""
    if not attributes or name not in attributes:
        return None
    a = attributes[name]
    return getattr(a, "value", a)


def _dbc_attributes(obj: Any) -> Mapping[str, Any] | None:
    dbc = getattr(obj, "dbc", None)
    return getattr(dbc, "attributes", None) if dbc is not None else None


def message_cycle_us(message: Any) -> float | None:
    """The cycle time of a cantools message.

    :param message: a ``cantools.database.can.Message``
    :returns: its ``GenMsgCycleTimeUs`` [µs] if set, else ``GenMsgCycleTime`` [ms] * 1000, else None
    """
    us = _attr(_dbc_attributes(message), "GenMsgCycleTimeUs")
    if us:
        return float(us)
    ms = getattr(message, "cycle_time", None)
    if ms:
        return float(ms) * 1000.0
    return None


def bus_load_report(
    db: Any,
    nominal_bitrate: float | None = None,
    data_bitrate: float | None = None,
    cycle_us: Mapping[str, float] | None = None,
) -> dict:
    """Worst-case bus load of the cyclic messages of a cantools ``Database``.

    FD messages (``message.is_fd``) are assumed to use the bit-rate switch (BRS), classical messages are sent
    entirely at the nominal rate.

    :param db: a ``cantools.database.can.Database``
    :param nominal_bitrate: the arbitration bit rate [bit/s]; default the database attribute ``Baudrate``
    :param data_bitrate: the data bit rate [bit/s]; default the database attribute ``BaudrateCANFD``
    :param cycle_us: cycle time per message name [µs], overriding the message attribute ``GenMsgCycleTimeUs``
        (authoritative) and ``message.cycle_time`` (ms, from ``GenMsgCycleTime``); a message with none of them
        is listed with ``cycle_us`` None and load 0
    :returns: ``{"nominal_bitrate", "data_bitrate", "messages": [...], "total_load"}``, each message a dict with
        ``name, frame_id, length, fd, cycle_us, bits_nominal, bits_data, frame_us, load`` where ``load`` is
        frame time / cycle time as a fraction (not percent)
    :raises ValueError: for a bit rate neither given nor in the DBC, or not > 0, or an override for an unknown
        message or not > 0
    """
    db_attrs = _dbc_attributes(db)
    if nominal_bitrate is None:
        nominal_bitrate = _attr(db_attrs, "Baudrate")
        if not nominal_bitrate:
            raise ValueError(
                "nominal_bitrate not given and the database has no 'Baudrate' attribute"
            )
    if data_bitrate is None:
        data_bitrate = _attr(db_attrs, "BaudrateCANFD")
        if not data_bitrate:
            raise ValueError(
                "data_bitrate not given and the database has no 'BaudrateCANFD' attribute"
            )
    nominal_bitrate = float(nominal_bitrate)
    data_bitrate = float(data_bitrate)
    if nominal_bitrate <= 0 or data_bitrate <= 0:
        raise ValueError(
            f"bit rates must be > 0, got nominal={nominal_bitrate}, data={data_bitrate}"
        )

    overrides = dict(cycle_us or {})
    names = {m.name for m in db.messages}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"cycle_us override for unknown message(s): {', '.join(unknown)}")

    rows = []
    total = 0.0
    for m in db.messages:
        fd = bool(getattr(m, "is_fd", False))
        ext = bool(getattr(m, "is_extended_frame", False))
        if m.name in overrides:
            cyc = float(overrides[m.name])
            if cyc <= 0:
                raise ValueError(f"cycle_us override for {m.name} must be > 0, got {cyc}")
        else:
            cyc = message_cycle_us(m)
        bits_n, bits_d = frame_bits(m.length, fd=fd, extended_id=ext, brs=fd)
        frame_us = (bits_n / nominal_bitrate + bits_d / data_bitrate) * 1e6
        load = frame_us / cyc if cyc else 0.0
        total += load
        rows.append(
            {
                "name": m.name,
                "frame_id": m.frame_id,
                "length": m.length,
                "fd": fd,
                "cycle_us": cyc,
                "bits_nominal": bits_n,
                "bits_data": bits_d,
                "frame_us": frame_us,
                "load": load,
            }
        )
    return {
        "nominal_bitrate": nominal_bitrate,
        "data_bitrate": data_bitrate,
        "messages": rows,
        "total_load": total,
    }


def format_report(report: dict) -> str:
    """Fixed-width table of a bus load report (load in %).

    :param report: what :func:`bus_load_report` returned
    :returns: the table's lines, joined
    """
    nb = report["nominal_bitrate"]
    db_ = report["data_bitrate"]
    head = (
        f"{'message':<22} {'id':>6} {'len':>3} {'fd':>3} {'cycle_us':>10} "
        f"{'bits_n':>6} {'bits_d':>6} {'frame_us':>9} {'load_%':>8}"
    )
    lines = [
        f"bus load, worst case, nominal {nb / 1e6:g} Mbit/s, data {db_ / 1e6:g} Mbit/s",
        head,
        "-" * len(head),
    ]
    for r in report["messages"]:
        cyc = "-" if r["cycle_us"] is None else f"{r['cycle_us']:.0f}"
        lines.append(
            f"{r['name']:<22} {'0x%X' % r['frame_id']:>6} {r['length']:>3} "
            f"{'yes' if r['fd'] else 'no':>3} {cyc:>10} {r['bits_nominal']:>6} "
            f"{r['bits_data']:>6} {r['frame_us']:>9.2f} {100.0 * r['load']:>8.3f}"
        )
    lines.append("-" * len(head))
    lines.append(f"{'total':<22} {'':>6} {'':>3} {'':>3} {'':>10} {'':>6} {'':>6} {'':>9} "
                 f"{100.0 * report['total_load']:>8.3f}")
    return "\n".join(lines)
