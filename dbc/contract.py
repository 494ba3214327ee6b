"""The DBC wire contract, bound by message and signal name.

Both nodes find their frames by *name* (``HRG_PICKOFF``, signal ``Cx``...) in whatever DBC they are given,
so a different frame layout (ids, signal order, bit widths, scaling) is a DBC edit, not a code change.
Frame ids, lengths, CAN FD flags, scaling and cycle times all come from the DBC.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools

from .busload import message_cycle_us
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

DEFAULT_DBC = Path(__file__).with_name("hrg.dbc")

PICKOFF = "HRG_PICKOFF"
FORCER = "HRG_FORCER"
STATUS = "HRG_STATUS"
TELEMETRY = "HRG_CTRL_TELEMETRY"

# The signals each message must carry: the contract's vocabulary.
REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    PICKOFF: ("Counter", "Cx", "Sx", "Cy", "Sy"),
    FORCER: ("CounterEcho", "Fxc", "Fxs", "Fyc", "Fys", "NcoFreqOffset"),
    STATUS: ("Mode", "FaultFlags", "BadFrames", "LateFrames", "MissingFrames", "ResentFrames", "Cycle"),
    TELEMETRY: ("Counter", "E", "Q", "Theta", "DeltaPhi", "OmegaCHat", "OmegaSHat", "TauCHat", "TauSHat",
                "AngleReadout"),
}

# HRG_STATUS Mode values (VAL_ table of the DBC) and FaultFlags bits.
MODE_STARTUP, MODE_RUN, MODE_SAFE, MODE_DONE = 0, 1, 2, 3
FAULT_PEER_SILENT, FAULT_SATURATED, FAULT_BAD_FRAME, FAULT_LATE = 1, 2, 4, 8

COUNTER_MODULO = 1 << 16  # the cycle counters' width in hrg.dbc; a DBC may choose another (see Codec)


class ContractError(Exception):
    """The DBC cannot serve as the contract (missing file, message, signal), or a value cannot be sent."""


class FrameError(Exception):
    """A received frame does not decode under the contract."""


@dataclass
class Codec:
    """Encoder/decoder of one message: clamps values to the signals' ranges and counts the clamps.

    Where the DBC lays the message out in whole bytes (every signal 8/16/32/64 bits on a byte boundary,
    one byte order, no multiplexing), frames are packed with one precompiled ``struct`` built from the
    cantools message definition (:class:`_Layout`), with cantools' own scaled<->raw conversions; any
    other layout, and any value the fast path does not take as is, goes through cantools.  Both give the
    same bytes and the same values (tested signal by signal against cantools).
    """

    message: cantools.database.Message
    saturated: int = 0
    _ranges: dict[str, tuple[float, float]] = field(default_factory=dict, repr=False)
    _layout: "_Layout | None" = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for sig in self.message.signals:
            lo, hi = _signal_range(sig)
            self._ranges[sig.name] = (lo, hi)
        self._layout = _Layout.build(self.message, self._ranges)
        self._can_kwargs = dict(arbitration_id=self.message.frame_id, is_extended_id=self.message.is_extended_frame,
                                is_fd=self.message.is_fd, bitrate_switch=self.message.is_fd)

    @property
    def frame_id(self) -> int:
        return self.message.frame_id

    @property
    def name(self) -> str:
        return self.message.name

    @property
    def cycle_us(self) -> float | None:
        """Cycle time [us] from the DBC (:func:`hrg_wire.busload.message_cycle_us`)."""
        return message_cycle_us(self.message)

    def modulo(self, signal: str) -> int:
        """Wrap-around of an unsigned integer counter signal (2**length)."""
        return 1 << self.message.get_signal_by_name(signal).length

    def encode(self, values: dict[str, float], timestamp: float = 0.0) -> can.Message:
        """A can.Message carrying ``values`` (physical units of the DBC), each clamped to its range.

        Non-finite values are refused: nothing undefined goes on the bus.
        """
        if self._layout is not None:
            got = self._layout.encode(values)
            if got is not None:
                data, clamps = got
                self.saturated += clamps
                return can.Message(data=data, timestamp=timestamp, **self._can_kwargs)
        clamped = {}
        for name, value in values.items():
            if not math.isfinite(value):
                raise ContractError(f"{self.name}.{name}: refusing to send non-finite value {value!r}")
            lo, hi = self._ranges[name]
            if value < lo:
                value, self.saturated = lo, self.saturated + 1
            elif value > hi:
                value, self.saturated = hi, self.saturated + 1
            clamped[name] = value
        data = self.message.encode(clamped, scaling=True, strict=False)
        return can.Message(arbitration_id=self.message.frame_id, data=data,
                           is_extended_id=self.message.is_extended_frame, is_fd=self.message.is_fd,
                           bitrate_switch=self.message.is_fd, timestamp=timestamp)

    def decode(self, msg: can.Message) -> dict[str, float]:
        """Physical values of a received frame; :class:`FrameError` if its length or payload is wrong."""
        if len(msg.data) != self.message.length:
            raise FrameError(f"{self.name}: {len(msg.data)} bytes, expected {self.message.length}")
        if self._layout is not None:
            return self._layout.decode(msg.data)
        try:
            return self.message.decode(msg.data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises several types for bad payloads
            raise FrameError(f"{self.name}: {exc}") from None


class _Layout:
    """A byte-aligned message as one ``struct.Struct``, built from its cantools definition.

    :meth:`build` checks the layout and generates two straight-line functions for the message (as
    ``collections.namedtuple`` and ``dataclasses`` do): per signal, in the message's signal order, the
    finiteness check, the clamp to the signal's range and cantools' scaled->raw conversion; and back.
    cantools' ``LinearConversion`` is inlined exactly as cantools computes it, ``(v - offset) / scale``
    rounded unless the raw value is a float, and ``raw * scale + offset``; other conversion classes are
    called (``numeric_scaled_to_raw`` / ``raw_to_scaled``), so the semantics are cantools' own.
    """

    _INT = {8: "b", 16: "h", 32: "i", 64: "q"}
    _FLOAT = {32: "f", 64: "d"}

    def __init__(self, encode, decode, fmt: str):
        self.encode = encode  # values -> (payload, clamps), or None: leave this call to cantools
        self.decode = decode  # payload -> {signal: physical value}
        self.format = fmt

    @classmethod
    def build(cls, message, ranges) -> "_Layout | None":
        if message.is_container or message.is_multiplexed() or not message.signals:
            return None
        orders = {s.byte_order for s in message.signals}
        if len(orders) != 1:
            return None
        big = orders == {"big_endian"}
        spans = []
        for sig in message.signals:
            table = cls._FLOAT if sig.is_float else cls._INT
            if sig.length not in table or sig.start % 8 != (7 if big else 0):
                return None  # cantools' start bit: the LSB (little endian), the MSB in sawtooth order (big)
            code = table[sig.length]
            spans.append((sig.start // 8, sig.start // 8 + sig.length // 8,
                          code if sig.is_float or sig.is_signed else code.upper()))
        ordered = sorted(range(len(spans)), key=lambda i: spans[i][0])
        fmt, pos, slot = ">" if big else "<", 0, [0] * len(spans)
        for k, i in enumerate(ordered):
            first, end, code = spans[i]
            if first < pos or end > message.length:
                return None  # overlapping, or outside the frame
            fmt += "x" * (first - pos) + code
            slot[i] = k
            pos = end
        fmt += "x" * (message.length - pos)

        ns: dict[str, Any] = {"_pack": struct.Struct(fmt).pack, "_unpack": struct.Struct(fmt).unpack,
                              "_isfinite": math.isfinite, "_num": (int, float), "_round": round,
                              "_errors": (KeyError, struct.error, OverflowError, TypeError, ValueError)}
        enc = [f"def encode(values):",
               f"    if len(values) != {len(spans)}:",
               f"        return None",
               f"    clamps = 0",
               f"    try:"]
        dec = [f"def decode(data):",
               f"    r = _unpack(data)",
               f"    return {{"]
        for i, sig in enumerate(message.signals):
            conv = getattr(sig.conversion, "_conversion", sig.conversion)  # NamedSignalConversion: its numbers
            lo, hi = ranges[sig.name]
            ns.update({f"lo{i}": lo, f"hi{i}": hi, f"off{i}": conv.offset, f"sc{i}": conv.scale,
                       f"to_raw{i}": conv.numeric_scaled_to_raw, f"to_phys{i}": conv.raw_to_scaled})
            if type(conv) is LinearConversion:
                raw = f"(v - off{i}) / sc{i}" if conv.is_float else f"_round((v - off{i}) / sc{i})"
            else:
                raw = f"to_raw{i}(v)"
            if type(conv) in (LinearConversion, LinearIntegerConversion):
                phys = f"r[{slot[i]}] * sc{i} + off{i}"
            elif type(conv) is IdentityConversion:
                phys = f"r[{slot[i]}]"
            else:
                phys = f"to_phys{i}(r[{slot[i]}], False)"
            enc += [f"        v = values[{sig.name!r}]",
                    f"        if not isinstance(v, _num):",
                    f"            return None",
                    f"        if lo{i} <= v <= hi{i}:",  # the common case; False for NaN
                    f"            pass" if math.isfinite(lo) and math.isfinite(hi) else
                    f"            if not _isfinite(v): return None",
                    f"        elif not _isfinite(v):",
                    f"            return None",
                    f"        elif v < lo{i}:",
                    f"            v = lo{i}; clamps += 1",
                    f"        else:",
                    f"            v = hi{i}; clamps += 1",
                    f"        r{i} = {raw}"]
            dec += [f"        {sig.name!r}: {phys},"]
        enc += [f"        return _pack({', '.join(f'r{i}' for i in ordered)}), clamps",
                f"    except _errors:",
                f"        return None"]
        dec += [f"    }}"]
        exec(compile("\n".join(enc + dec), f"<codec {message.name}>", "exec"), ns)
        return cls(ns["encode"], ns["decode"], fmt)


def _signal_range(sig) -> tuple[float, float]:
    """Physical range of a signal: its declared [min|max], narrowed to what its raw bits can carry."""
    if sig.is_float:
        raw_lo, raw_hi = -math.inf, math.inf
    elif sig.is_signed:
        raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << sig.length) - 1
    a, b = sorted((raw_lo * sig.scale + sig.offset, raw_hi * sig.scale + sig.offset))
    if sig.minimum is not None:
        a = max(a, sig.minimum)
    if sig.maximum is not None:
        b = min(b, sig.maximum)
    return a, b


class Contract:
    """The four messages of the contract, looked up by name in a DBC file."""

    def __init__(self, db: cantools.database.Database, source: str = "<dbc>"):
        self.db = db
        self.source = source
        missing = []
        for msg_name, signals in REQUIRED_SIGNALS.items():
            try:
                msg = db.get_message_by_name(msg_name)
            except KeyError:
                missing.append(msg_name)
                continue
            names = {s.name for s in msg.signals}
            missing += [f"{msg_name}.{s}" for s in signals if s not in names]
        if missing:
            raise ContractError(f"{source}: DBC lacks {', '.join(missing)}")
        self.pickoff = Codec(db.get_message_by_name(PICKOFF))
        self.forcer = Codec(db.get_message_by_name(FORCER))
        self.status = Codec(db.get_message_by_name(STATUS))
        self.telemetry = Codec(db.get_message_by_name(TELEMETRY))
        self.codecs = {c.frame_id: c for c in (self.pickoff, self.forcer, self.status, self.telemetry)}
        if len(self.codecs) != 4:
            raise ContractError(f"{source}: the contract's messages need distinct frame ids")

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Contract":
        """Load and check a DBC; every failure is one :class:`ContractError` line."""
        path = Path(path) if path else DEFAULT_DBC
        try:
            db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
        except FileNotFoundError:
            raise ContractError(f"{path}: no such DBC file") from None
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ContractError(f"{path}: not a valid DBC: {first}") from None
        return cls(db, str(path))

    def total_saturated(self) -> int:
        return sum(c.saturated for c in self.codecs.values())
