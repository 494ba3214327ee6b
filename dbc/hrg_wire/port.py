"""A node's end of the bus: sends and receives contract frames, classifies and counts everything else, logs.

Whatever a bus yields, :meth:`Port.recv` returns only frames the node can use: a contract message the node
receives, with the contract's id (and id length), CAN FD flag and data length.  Everything else is counted
by kind (:data:`RX_KINDS`) and ignored -- never raised:

- ``undecodable``: the bus raised while receiving (e.g. a datagram on a udp_multicast group that is not a
  python-can frame, or a frame python-can refuses to build); ``error_frame``, ``remote_frame``;
- ``unknown_id``: an id (11- or 29-bit, compared with its length) the contract does not have;
- ``wrong_format``: a contract id as a classic CAN frame where the DBC says CAN FD (or the reverse);
- ``wrong_length``: a contract id with a data length other than the DBC's;
- ``foreign_own_id``: a frame on an id this node sends, that this node did not send (another node
  transmitting on it).  On a bus that loops a node's frames back to it (python-can's udp_multicast,
  or ``receive_own_messages``), a frame byte for byte one of the node's last :data:`ECHO_MEMORY` frames
  sent on that id whose echo has not come back yet is taken for that echo (``echo``, see below): each frame
  sent is taken back once, so a replay of it after its echo is foreign.

What a returned frame says is then for the node to judge (E2E check, counters: :mod:`hrg_wire.contract`).

Raw frames: where the bus has a raw API (``send_frame``, ``recv_frame``, ``frame_message`` and ``frame_flags``:
localbus's, ``can_localbus.LocalBus``), the port builds no ``can.Message`` for a contract frame it returns: it
returns a :class:`Frame` (the fields of a message the nodes read: ``arbitration_id``, ``is_extended_id``,
``is_fd``, ``bitrate_switch``, ``data``, ``timestamp``); and it sends a :class:`Frame` (what a compiled cycle
packs) as its fields too.  Every other frame it receives is made the ``can.Message`` the bus's ``recv`` would
have given (``frame_message``) and judged as above; a logger gets the messages of all, field for field those of
the Message path.  On any other bus (socketcan, udp_multicast, virtual) frames are ``can.Message``s both ways (a
:class:`Frame` sent as its message).

Echoes: python-can's ``udp_multicast`` (this project always opens it with hop_limit=0) delivers every
frame to its sender too (IP multicast loop-back is what lets the other process on this host hear it);
``localbus`` (the default), SocketCAN and ``virtual`` do not loop them back unless ``receive_own_messages``.

In real time, while its peer runs, a node polls for the next frame instead of sleeping
(``recv(poll=True)``): the next frame is due within a cycle, and a sleeping process is woken late.  In
lock-step the next frame is due within a round trip, which the bus's own polling covers (localbus's
``poll_us``, :mod:`hrg_node.bus`).

Logging: every frame sent (marked ``is_rx = False``, stamped at the send) and every frame received from
the bus (stamped by the bus: the kernel, where it can; a stamp no log can hold, NaN or inf, is replaced by
the time the frame was read: :func:`loggable`) goes to the optional ``can.Listener`` (a
``can.Logger``; the nodes' is :class:`hrg_node.logwriters.GuardedWriter`), **in time-stamp order**: a node reads a frame some time after it arrived, and may have
sent its own frames meanwhile, so frames are held for :data:`LOG_HORIZON_S` and handed over sorted, in
batches, off the lock-step critical path; the rest at :meth:`Port.flush_log` (the nodes: when the logger is
stopped, :func:`hrg_node.runtime.flush_before_stop`).  (A frame read more than
LOG_HORIZON_S after it arrived, a node stalled that long, could still come out of order.)
"""

from __future__ import annotations

import bisect
import copy
import math
import time
from collections import deque

import can

from .contract import Codec, Contract

RX_KINDS = ("undecodable", "error_frame", "remote_frame", "unknown_id", "wrong_format", "wrong_length",
            "foreign_own_id")
# Frames sent remembered to tell the node's own echoes from foreign frames on its ids: 2 s of a 2 kHz node's
# frames, so that a node that falls behind in reading (a loaded host) still knows its echoes (at 64, a real-time
# udp_multicast run at load 3.8 counted 138 of its own echoes as foreign).
ECHO_MEMORY = 4096
RX_SAMPLES = 20        # rejected receptions described in the results, the first ones of a run
LOG_HORIZON_S = 0.2    # frames are held this long before they are logged, to be logged in time order
LOG_BATCH = 256        # ... and handed to the logger in batches of about this many


# Longest single bus receive while polling (Port.recv poll=True): below the bus's polling time (localbus's
# poll_us, hrg_node.bus.NODE_POLL_US, 300 us), so that the bus polls through it.  Why poll at all: a process
# sleeping between frames is woken late, sometimes by milliseconds, on the reference VM.  Real time,
# steady-state ticks missed, 4 alternating pairs of 10 s runs (udp_multicast, polling as localbus does now):
# 1 kHz 1.3-21 % sleeping between frames, 0.6-0.9 % polling; 2 kHz 3.3-35 % -> 1.1-1.6 %; 4 kHz (300 us of
# polling already span the 250 us cycle) 2.5-3.7 % -> 1.4-3.6 %.
POLL_SLICE_S = 200e-6


class Frame:
    """A contract frame as its fields, no ``can.Message``: what the port returns from a bus's raw API, and what a
    compiled cycle packs to send (:meth:`hrg_wire.compiled.Packer.sent`).  It has the fields of a ``can.Message``
    that the nodes read of a frame, so that they handle either alike; a data frame (never remote, error or ESI).

    :param arbitration_id: the identifier
    :param is_extended_id: a 29-bit identifier
    :param is_fd: a CAN FD frame
    :param bitrate_switch: with BRS
    :param data: the payload
    :param timestamp: received: the bus's stamp; sent: :meth:`Port.send`'s [s since 1970]
    :param is_rx: received (False: sent)
    """

    __slots__ = ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch", "data", "timestamp", "is_rx")
    is_remote_frame = is_error_frame = error_state_indicator = False

    def __init__(self, arbitration_id: int, is_extended_id: bool, is_fd: bool, bitrate_switch: bool,
                 data: bytes | bytearray, timestamp: float = 0.0, is_rx: bool = True):
        self.arbitration_id, self.is_extended_id, self.is_fd, self.bitrate_switch = (arbitration_id, is_extended_id,
                                                                                     is_fd, bitrate_switch)
        self.data, self.timestamp, self.is_rx = data, timestamp, is_rx

    @property
    def dlc(self) -> int:
        return len(self.data)

    def message(self) -> can.Message:
        """The ``can.Message`` of this frame (for a bus without the raw API, and a sent frame's log entry)."""
        return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                           is_extended_id=self.is_extended_id, is_fd=self.is_fd, bitrate_switch=self.bitrate_switch,
                           data=bytearray(self.data), is_rx=self.is_rx)


class Port:
    def __init__(self, bus: can.BusABC, contract: Contract, sends: tuple[Codec, ...],
                 receives: tuple[Codec, ...], logger: can.Listener | None = None):
        self.bus = bus
        self.contract = contract
        self.own = {(c.frame_id, c.message.is_extended_frame) for c in sends}
        self.accepts = {(c.frame_id, c.message.is_extended_frame): c for c in receives}
        self.logger = logger
        self.sent = 0
        self.received = 0
        self.send_timeout: float | None = None  # None: the bus's own (block); see send()
        self.tx_dropped = 0
        self.echo = 0
        self.rx = dict.fromkeys(RX_KINDS, 0)
        self.rx_samples: list[dict] = []  # the first rejected receptions, described
        # (id, payload) of frames sent, where the bus loops them back (echo detection); else None
        self._echoes = Echoes(ECHO_MEMORY) if _loops_back(bus) else None
        self._unlogged: list[can.Message] = []  # sent and received, not yet handed to the logger
        self.unpackers: dict[str, object] = {}  # message name -> its compiled accept (hrg_wire.accept.compile_accept)
        self.raw = has_raw_api(bus)  # frames as their fields (module doc)
        self._receive = bus.recv_frame if self.raw else bus.recv
        if self.raw:
            f = bus.frame_flags
            # a frame the port returns: (id, its flags but BRS, ESI, own) -> codec, length, extended, FD
            self._mask = f.extended | f.remote | f.error | f.fd
            self._raw_accepts = {(c.frame_id, (f.extended if c.message.is_extended_frame else 0)
                                  | (f.fd if c.message.is_fd else 0)):
                                 (c, c.message.length, c.message.is_extended_frame, c.message.is_fd) for c in receives}
            self._ext, self._fd, self._brs = f.extended, f.fd, f.brs

    def send(self, msg: can.Message | Frame) -> None:
        """Send, log and remember ``msg`` (a :class:`Frame` with the bus's ``send_frame`` where it has the raw
        API, as its ``can.Message`` otherwise).  With :attr:`send_timeout` set (a real-time node whose clock runs)
        the bus is given that long (python-can's ``send(msg, timeout)``; localbus: how long it holds frames for
        a full member before that member is overrun; 0: at once) and a frame it refuses (``can.CanError``: a full
        transmit queue) is dropped and counted in :attr:`tx_dropped`, never waited for."""
        msg.timestamp = time.time()
        msg.is_rx = False
        try:
            if msg.__class__ is not Frame:
                self.bus.send(msg, self.send_timeout)
            elif self.raw:
                self.bus.send_frame(msg.arbitration_id, msg.data, (self._ext if msg.is_extended_id else 0)
                                    | (self._fd if msg.is_fd else 0) | (self._brs if msg.bitrate_switch else 0),
                                    self.send_timeout)
            else:
                self.bus.send(msg.message(), self.send_timeout)
        except can.CanError:
            if self.send_timeout is None:
                raise
            self.tx_dropped += 1
            return
        self.sent += 1
        if self._echoes is not None:
            self._echoes.add((msg.arbitration_id, bytes(msg.data)))
        if self.logger is not None:
            # the node may send the same object again (re-send): the log gets a copy
            self._unlogged.append(msg.message() if msg.__class__ is Frame else copy.copy(msg))
            if len(self._unlogged) >= LOG_BATCH:
                self.flush_log(msg.timestamp - LOG_HORIZON_S)

    def recv(self, timeout: float, poll: bool = False) -> tuple[Codec, can.Message | Frame] | None:
        """The next usable frame (see the module's doc) within ``timeout`` seconds, with its codec; None on
        timeout.  Anything else received meanwhile is counted in :attr:`rx` and skipped.

        ``poll``: the peer is running, a frame is due within a cycle: keep the bus polling up to the
        timeout instead of sleeping, by receiving in slices of :data:`POLL_SLICE_S`, each of which the bus
        polls through before it would sleep (localbus ``poll_us``; where the bus does not poll, or has
        suspended polling under CPU contention, a slice is a short sleep)."""
        deadline = time.monotonic() + max(timeout, 0.0)
        receive, raw = self._receive, self.raw
        while True:
            left = max(deadline - time.monotonic(), 0.0)
            try:
                got = receive(POLL_SLICE_S if poll and left > POLL_SLICE_S else left)
            except Exception as exc:  # noqa: BLE001 -- whatever a bus raises on a bad reception, never ours
                self.reject("undecodable", None, f"{type(exc).__name__}: {_cause(exc)}")
                if time.monotonic() >= deadline:
                    return None
                continue
            if got is None:
                if poll and left > POLL_SLICE_S:
                    continue
                return None
            if raw:
                arbitration_id, flags, _, data, stamp = got
                hit = self._raw_accepts.get((arbitration_id, flags & self._mask))
                if hit is not None and len(data) == hit[1]:
                    self.received += 1
                    if self.logger is not None:
                        self._unlogged.append(self._received_message(got))
                    return hit[0], Frame(arbitration_id, hit[2], hit[3], bool(flags & self._brs), data, stamp)
                got = self.bus.frame_message(got)
            judged = self._judge(got)
            if judged is not None:
                return judged

    def _received_message(self, frame: tuple) -> can.Message:
        """The message a logger gets of a raw frame received: the bus's ``recv``'s, marked received."""
        msg = self.bus.frame_message(frame)
        msg.is_rx = True
        return loggable(msg)

    def _judge(self, msg: can.Message) -> tuple[Codec, can.Message] | None:
        """A message received: it with its codec if it is usable, else None (an echo, or counted and sampled)."""
        # received by this node (python-can's socketcan marks every frame a local socket sent, on vcan all
        # of them, is_rx = False: in this node's log a frame is Rx when this node received it)
        msg.is_rx = True
        key = (msg.arbitration_id, msg.is_extended_id)
        codec = self.accepts.get(key)
        if codec is not None and not msg.is_error_frame and not msg.is_remote_frame:
            if msg.is_fd == codec.message.is_fd and len(msg.data) == codec.message.length:
                self.received += 1
                if self.logger is not None:
                    self._unlogged.append(loggable(msg))
                return codec, msg
        if self._echoes is not None and key in self.own and not msg.is_error_frame \
                and self._echoes.take((key[0], bytes(msg.data))):
            self.echo += 1
            return None
        self.received += 1
        if self.logger is not None:
            self._unlogged.append(loggable(msg))
        self.reject(self._kind(msg, key, codec), msg)
        return None

    def _kind(self, msg: can.Message, key: tuple[int, bool], codec: Codec | None) -> str:
        if msg.is_error_frame:
            return "error_frame"
        if msg.is_remote_frame:
            return "remote_frame"
        if key in self.own:
            return "foreign_own_id"
        if codec is None:
            return "unknown_id"
        return "wrong_format" if msg.is_fd != codec.message.is_fd else "wrong_length"

    def reject(self, kind: str, msg: can.Message | None, why: str = "") -> None:
        """Count a reception the node cannot use, and describe it while fewer than :data:`RX_SAMPLES` are.

        :param kind: what it was, one of :data:`RX_KINDS`
        :param msg: the frame, or None where the bus raised instead of yielding one
        :param why: the error, in one line ("" for none)
        """
        self.rx[kind] += 1
        if len(self.rx_samples) < RX_SAMPLES:
            sample = {"kind": kind, "wall_time": time.time()}
            if msg is not None:
                sample.update(id=msg.arbitration_id, extended=msg.is_extended_id, fd=msg.is_fd,
                              length=len(msg.data), data=bytes(msg.data).hex())
            if why:
                sample["error"] = why
            self.rx_samples.append(sample)

    def rejected(self) -> int:
        """Receptions counted and ignored so far (all kinds)."""
        return sum(self.rx.values())

    def flush_log(self, until: float = math.inf) -> None:
        """Hand the frames stamped up to ``until`` (all: the default) to the logger, in time-stamp order."""
        self._unlogged.sort(key=_stamp)
        n = bisect.bisect_right(self._unlogged, until, key=_stamp)
        pending, self._unlogged = self._unlogged[:n], self._unlogged[n:]
        for msg in pending:
            self.logger.on_message_received(msg)

    def counts(self) -> dict[str, int]:
        return {"sent": self.sent, "tx_dropped": self.tx_dropped, "received": self.received, "echo": self.echo,
                **self.rx}


class Echoes:
    """The last ``size`` frames sent, (id, payload), whose echo has not come back yet (a multiset)."""

    def __init__(self, size: int):
        self.size = size
        self._order: deque[tuple[int, bytes]] = deque()
        self._pending: dict[tuple[int, bytes], int] = {}

    def add(self, key: tuple[int, bytes]) -> None:
        if len(self._order) == self.size:
            self._forget(self._order.popleft())
        self._order.append(key)
        self._pending[key] = self._pending.get(key, 0) + 1

    def take(self, key: tuple[int, bytes]) -> bool:
        """Whether ``key`` is the echo of a frame sent (then it is taken: each frame comes back once)."""
        if key not in self._pending:
            return False
        self._forget(key)
        return True

    def _forget(self, key: tuple[int, bytes]) -> None:
        n = self._pending.get(key, 0)
        if n > 1:
            self._pending[key] = n - 1
        elif n:
            del self._pending[key]


# The time stamps every log format holds [s since 1970]: BLF and MF4 write the first and last as calendar
# dates, which end with the year 9999.
LOG_TIME_RANGE_S = (0.0, 253402300799.0)


def loggable(msg: can.Message) -> can.Message:
    """``msg`` as the log gets it: a frame whose time stamp is not a time a log can hold (NaN, inf, before
    1970, after the year 9999: :data:`LOG_TIME_RANGE_S`; a bus may yield any float) is logged as a copy
    stamped with the time it was read (``time.time()``), so that it neither breaks the log's time order nor
    its writer (python-can's BLF writer raised on a NaN stamp and then lost the whole log at stop).  A stamp of
    -0.0 is logged as 0.0, the same instant: the ASC writer printed it "-0.000000", which its reader skips (a
    frame lost from the log)."""
    t = msg.timestamp
    if isinstance(t, (int, float)) and LOG_TIME_RANGE_S[0] <= t <= LOG_TIME_RANGE_S[1]:
        if t != 0.0 or math.copysign(1.0, t) > 0.0:
            return msg
        msg = copy.copy(msg)
        msg.timestamp = 0.0
        return msg
    msg = copy.copy(msg)
    msg.timestamp = time.time()
    return msg


def _stamp(msg: can.Message) -> float:
    return msg.timestamp


def has_raw_api(bus: can.BusABC) -> bool:
    """Whether ``bus`` sends and receives frames as their fields (module doc): localbus's raw API."""
    return all(callable(getattr(bus, name, None)) for name in ("send_frame", "recv_frame", "frame_message")) \
        and getattr(bus, "frame_flags", None) is not None


def _loops_back(bus: can.BusABC) -> bool:
    """Whether the bus delivers this node's own frames back to it."""
    from can.interfaces.udp_multicast import UdpMulticastBus
    return isinstance(bus, UdpMulticastBus) or bool(getattr(bus, "receive_own_messages", False))


def _cause(exc: BaseException) -> str:
    """One line: the exception's text and, where it wraps another (python-can does), the wrapped one's."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    inner = exc.__cause__ or exc.__context__
    if inner is not None and str(inner).strip():
        text = f"{text} ({str(inner).strip().splitlines()[0]})" if text else str(inner).strip().splitlines()[0]
    return text[:200]
