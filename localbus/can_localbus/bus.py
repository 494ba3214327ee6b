"""``LocalBus``: a CAN bus between the processes of one Linux host and one user, serverless.

A channel name is a bus; every bus instance opened on it is a member.  Each member has a datagram socket in
the abstract namespace (:mod:`.members`); a frame sent is one datagram (:mod:`.wire`) written to every
other member's socket, in one ``sendto`` each, stamped with the sender's ``time.time()``.

Access (:mod:`.access`): a bus sends to a member only if the kernel says a user it admits owns that
member's socket, and reads a datagram only if the kernel's credentials on it name such a user; anything
else is counted (:attr:`LocalBus.stats`), never delivered.

No member stalls a sender: a send never waits.  The kernel queues at most ``net.unix.max_dgram_qlen`` + 1
datagrams (11 by default) per receiving socket; the frames for a member whose queue is full are *held* by
the sender, in order, and handed over as soon as the member has room (at the sender's next send, and by a
thread of the bus every :data:`CATCH_UP_S` while any are held; at shutdown).  A member that keeps reading
(never ``send_timeout`` without taking a frame) so loses nothing.  One that has taken none of its held
frames for ``send_timeout`` (or has :data:`HOLD_MAX` frames held) is *overrun*: its held frames and later
frames are counted as undelivered to it, and when it has room again it first gets an error frame
(``CAN_ERR_CRTL_RX_OVERFLOW``, as SocketCAN reports an overflow).  A member still overrun (no room at all)
:data:`EVICT_AFTER_S` later is *evicted*: this bus sends it nothing more.  Never a silent loss.

Wire time (``bitrate=``, ``data_bitrate=``): each frame reaches the others when it has ended on the bus, its
time counted from its exact bits (:mod:`.bittime`), one frame at a time on the channel across all processes
and the lowest arbitration field first of those waiting (:mod:`.schedule`, a shared-memory file per channel;
the datagram, format :data:`wire.TIMED`, carries the frame's sequence number in it).  A receive reads every
datagram queued and hands out the frame that ends first, once it has ended.

Membership: a member binds its sockets first, then reads the members from the kernel and sends every bus
on the channel a hint (``HELLO``) to its control socket.  Before every send a member checks its control
socket (one ``poll``, no wait); when a hint from an admitted user is there it reads the members from the
kernel again.  So a frame sent after a member's constructor returned reaches it, also when two members join
at once (each binds before it reads: the later one sees the earlier, or both see each other).  A member that
shuts down closes its data socket, then sends ``BYE`` hints; one that dies (``kill -9``) is gone with its
process: a send to it fails with ``ECONNREFUSED`` and drops it.  A send-only bus (``receive=False``) binds
no data socket: it is no member anyone sends to, and it learns of members by the same hints.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from typing import Any, Optional, Union

import can
from can import BusABC, BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from . import access, bittime, kfilter, members, schedule, wire
from .polling import Polling

DEFAULT_CHANNEL = "default"
# How long a member may go without taking the frames held for it (its queue full) before it is overrun [s]:
# far longer than any reader's normal pause (a scheduling delay, a log file flushed), short enough that a
# stopped reader (a logger suspended with Ctrl-Z) is reported.  No send ever waits for it.
SEND_TIMEOUT_S = 1.0
HOLD_MAX = 65536      # frames held for one member at most (memory: ~8 MB); one more and it is overrun
EVICT_AFTER_S = 10.0  # a member overrun that long without room again is evicted: sent nothing more [s]
CATCH_UP_S = 1e-3     # while frames are held, they are handed over this often (a thread of the bus) [s]
POLL_US_MAX = 1e6  # poll_us: beyond a second it is a busy loop, not a poll before sleeping
# With wire time (bitrate=): a receive sleeps (select) to this much before a frame's end on the bus, then reads
# the clock until it is there; never longer, so a real-time thread cannot freeze a 2-core host [s]
DEADLINE_POLL_S = 100e-6
_DONTWAIT = socket.MSG_DONTWAIT
OWN_COPY = "(own copy)"  # the member name of this bus's own copies (receive_own_messages)
_log = logging.getLogger("can.localbus")


class LocalBus(BusABC):
    """A python-can bus between processes of this host over abstract AF_UNIX datagram sockets (Linux).

    :param channel: the bus: any name of :data:`can_localbus.members.CHANNEL_RULE`; every bus opened with
        it, in any process of this host (and network namespace) of an admitted user, is on the same bus.
    :param receive_own_messages: also receive the frames this bus sends (``is_rx = False``).
    :param receive: ``False`` for a bus that only sends (``can.player``, a frame injector): it is no member
        the others send to, so it never fills up (and :meth:`recv` never returns a frame).
    :param fd: CAN FD (default); with ``False`` sending an FD frame raises and FD frames are not received.
    :param poll_us: how long a receive polls for a frame before it sleeps [µs] (default 0: sleep at once),
        paused while the process waits for a CPU (:mod:`can_localbus.polling`): for a peer that answers
        within microseconds, on a virtual machine whose idle CPU wakes slowly.
    :param send_timeout: how long [s] a member whose receive queue is full may go without taking any of the
        frames held for it before it is overrun, for a :meth:`send` with ``timeout=None`` (``inf``: until
        :data:`HOLD_MAX` are held).
    :param group: also admit the users of this group (name or gid); default: only this process's user.
    :param claim: claim the channel (:func:`can_localbus.members.claim`): a second bus or run claiming it
        fails to open (``can.CanInitializationError``) while this one is open.
    :param state: :attr:`BusState.ACTIVE`, or :attr:`BusState.PASSIVE` (listen only: sending raises).
    :param can_filters: python-can filters, applied in the kernel (a socket filter) and again in software.
    :param bitrate: the nominal (arbitration) bit rate [bit/s]: model wire time.  Each frame reaches the other
        members when it has ended on the bus (:mod:`can_localbus.bittime`: its exact bits, stuff bits and CRC
        included), one frame at a time on the channel across all processes, the lowest identifier first of
        those waiting (:mod:`can_localbus.schedule`); :attr:`stats` reports the bus load.  Every member of the
        channel that gives a bit rate must give the same (``can.CanInitializationError`` otherwise).
        Default: no wire time, frames delivered at once.
    :param data_bitrate: CAN FD's data bit rate [bit/s] for frames with BRS (default: ``bitrate``).
    :param kwargs: python-can's other common options (``timing``...): accepted, and meaningless here.
    """

    def __init__(self, channel: str = DEFAULT_CHANNEL, receive_own_messages: bool = False, fd: bool = True,
                 send_timeout: float = SEND_TIMEOUT_S, receive: bool = True, poll_us: float = 0.0,
                 group: Optional[Union[str, int]] = None, claim: bool = False,
                 state: BusState = BusState.ACTIVE,
                 can_filters: Optional[CanFilters] = None, bitrate: Optional[float] = None,
                 data_bitrate: Optional[float] = None, **kwargs: Any) -> None:
        if not sys.platform.startswith("linux"):
            raise can.CanInterfaceNotImplementedError("localbus needs Linux (abstract AF_UNIX sockets)")
        self.channel = members.check_channel(channel)
        self.send_timeout = _number("send_timeout", send_timeout, "seconds", math.inf)
        poll_us = _number("poll_us", poll_us, "microseconds", POLL_US_MAX)
        if bitrate is None and data_bitrate is not None:
            raise ValueError("localbus: data_bitrate needs bitrate")
        self.bitrate = None if bitrate is None else _rate("bitrate", bitrate)
        self.data_bitrate = None if bitrate is None else _rate("data_bitrate", data_bitrate or bitrate)
        self._schedule: Optional[schedule.Schedule] = None
        self._rx: list[tuple[int, tuple]] = []  # with wire time: frames received whose end is not fixed yet
        self._rx_fixed: list[tuple[float, int, tuple]] = []  # and those whose end is (a heap by end)
        self.receive_own_messages = bool(receive_own_messages)
        self.receive = bool(receive)
        if self.receive_own_messages and not self.receive:
            raise ValueError("localbus: receive_own_messages needs receive=True")
        self.uids = access.allowed_uids(group)  # the users admitted
        self._admitted = access.credential_keys(self.uids)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        self._state = BusState.ACTIVE
        self.state = state
        self._polling = Polling(poll_us) if poll_us > 0 else None
        self.undelivered = 0
        self.undelivered_to: dict[str, int] = {}  # member -> frames not delivered to it (overruns)
        self.refused: dict[str, int] = {}  # socket name on the channel -> owner uid (not admitted / no member name)
        self.refused_datagrams = 0  # datagrams whose sender is no admitted user: not read
        self.invalid = 0  # datagrams of admitted users that are no valid frame (wire.unpack): dropped
        self.evicted: list[str] = []
        self._ctl = self._sock = self._claim = None
        self._peers: tuple[tuple[str, bytes], ...] = ()
        self._targets = self._peers  # the peers, and this bus itself with receive_own_messages
        self._overrun: dict[str, int] = {}  # member -> frames not delivered to it since it was overrun
        self._overrun_since: dict[str, float] = {}  # member -> time.monotonic() when it was overrun
        self._held: dict[str, _Held] = {}  # member -> the frames held for it
        self._courier: Optional[threading.Thread] = None  # started while frames are held (_carry)
        self._lock = threading.RLock()  # over the held frames: a send and a receive (Notifier) may both hand them
        self.member = ""
        self.kernel_filtered = False  # whether the receive filters run in the kernel (see kfilter)
        try:
            if claim:
                self._claim = members.claim(self.channel)
            self._open()
            if self.bitrate is not None:
                self._schedule = schedule.Schedule(self.channel, self.bitrate, self.data_bitrate, fresh=not self._peers,
                                                   gid=None if group is None else access.group_id(group))
                self._opened = (time.monotonic(), *self._schedule.totals())
                pid, bits = self.member.split(".")
                self._sender = int(pid) << 32 | int(bits, 16)  # this bus in the schedule
        except (OSError, ValueError) as exc:
            self._close_sockets()
            text = (str(exc) if isinstance(exc, (members.ChannelClaimed, ValueError))
                    else f"localbus channel {self.channel}: {exc}")
            raise can.CanInitializationError(text) from exc
        self.channel_info = f"localbus channel {self.channel} (member {self.member})"
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- membership -----------------------------------------------------------------------------------
    def _open(self) -> None:
        for _ in range(8):  # a member name taken (vanishingly rare): draw another
            member = members.new_member()
            ctl = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                ctl.bind(members.control_address(self.channel, member))
            except OSError:
                ctl.close()
                continue
            self._ctl, self.member = ctl, member
            break
        else:
            raise OSError("no free member name")
        access.pass_credentials(self._ctl)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.settimeout(None)  # blocking: waits happen in the kernel (select)
        self._own = members.data_address(self.channel, self.member)
        if self.receive:
            access.pass_credentials(self._sock)
            self._sock.bind(self._own)
        self._rlist = [self._sock]
        data_ready = select.poll()
        data_ready.register(self._sock, select.POLLIN)
        self._ready = data_ready.poll  # (0): is a datagram there? one system call, no exception
        poller = select.poll()
        poller.register(self._ctl, select.POLLIN)
        self._hinted = poller.poll
        self._read_members()
        if self.receive:  # every bus on the channel (a send-only one too) must now send to this one
            hello = wire.membership(wire.HELLO, self.member)
            for member, uid in members.controls(self.channel):
                if member != self.member and uid in self.uids and members.MEMBER_RE.fullmatch(member):
                    self._hint(hello, member)

    def _read_members(self) -> None:
        """The other members, as the kernel lists them now: those of admitted users, not evicted."""
        peers = []
        for member, uid in members.members(self.channel):
            if member == self.member or member in self.evicted:
                continue
            if uid in self.uids and members.MEMBER_RE.fullmatch(member):
                peers.append((member, members.data_address(self.channel, member)))
            elif member not in self.refused:
                self.refused[member] = uid
                _log.warning("localbus channel %s: refused member %r of user id %d (admitted: %s)", self.channel,
                             member, uid, sorted(self.uids))
        self._set_peers(tuple(peers))

    def _hint(self, datagram: bytes, member: str) -> None:
        try:
            self._ctl.sendto(datagram, _DONTWAIT, members.control_address(self.channel, member))
        except OSError:
            # gone (ECONNREFUSED), or its control queue is full (EAGAIN): it has hints to read already and
            # reads the members from the kernel when it does (a full queue: whoever filled it), which lists
            # this member
            pass

    def _refresh(self) -> None:
        """Read every pending hint, then, if one came from an admitted user or the queue was full (an
        admitted one may have found no room), the members from the kernel."""
        read = admitted = 0
        recvmsg, size = self._ctl.recvmsg, access.ANCILLARY_SIZE
        while True:
            try:
                _, ancillary, _, _ = recvmsg(256, size, _DONTWAIT)
            except OSError:  # BlockingIOError: read them all
                break
            read += 1
            if access.sender_uid_key(ancillary) in self._admitted:
                admitted += 1
            else:
                self.refused_datagrams += 1
        if admitted or read >= MAX_DGRAM_QLEN:
            self._read_members()

    def _drop(self, gone: list[str]) -> None:
        self._set_peers(tuple(p for p in self._peers if p[0] not in gone))
        for member in gone:
            self._overrun.pop(member, None)
            self._overrun_since.pop(member, None)
            self._held.pop(member, None)

    def _set_peers(self, peers: tuple[tuple[str, bytes], ...]) -> None:
        self._peers = peers
        self._targets = peers + ((OWN_COPY, self._own),) if self.receive_own_messages else peers

    @property
    def peers(self) -> list[str]:
        """The other members this bus currently sends to (their member names)."""
        return [m for m, _ in self._peers]

    @property
    def stats(self) -> dict[str, Any]:
        """What this bus refused, dropped and could not deliver so far (counts; JSON-ready); with wire time
        also ``wire``: the bit rates, and since this bus opened the frames that had the channel's bus
        (``frames``, every member's), their wire time in all (``busy_s``) and its fraction of the time
        (``load``)."""
        stats = {"refused_members": len(self.refused), "refused_datagrams": self.refused_datagrams,
                 "invalid_datagrams": self.invalid, "undelivered": self.undelivered,
                 "undelivered_to": dict(self.undelivered_to), "evicted": list(self.evicted),
                 "held": sum(len(h.frames) for h in self._held.values())}
        if self._schedule is not None and not self._schedule.closed:
            with self._schedule.locked():
                self._schedule.settle(time.monotonic())
                frames, busy = self._schedule.totals()
            since, frames0, busy0 = self._opened
            elapsed = time.monotonic() - since
            stats["wire"] = {"bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "frames": frames - frames0,
                             "busy_s": busy - busy0, "load": (busy - busy0) / elapsed if elapsed > 0 else 0.0}
        return stats

    # -- python-can ------------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """Write ``msg`` to every member; never waits.  A member whose queue is full gets it later, in
        order (held, see the module's doc), unless it takes none of its held frames for ``timeout`` seconds
        (None: :attr:`send_timeout`): then it is *overrun* (see :attr:`undelivered`).  Raises
        :class:`can.CanOperationError` only for this bus's own faults (shut down, passive, a frame that
        cannot be sent)."""
        self._send(msg.arbitration_id, wire.flags_of(msg), msg.dlc, msg.data if msg.data is not None else b"",
                   timeout)

    # -- the raw API: frames as their fields, no can.Message ---------------------------------------------
    frame_flags = wire.FLAGS  # the bits of a frame's flags byte, by name (send_frame, recv_frame)

    def send_frame(self, arbitration_id: int, data: bytes, flags: int, timeout: Optional[float] = None,
                   dlc: Optional[int] = None) -> None:
        """:meth:`send` of a frame given as its fields, without a ``can.Message``: the same frame on the bus,
        the same semantics (never waits; wire time with ``bitrate``), the same errors.

        :param arbitration_id: the identifier
        :param data: the data bytes (``bytes`` or ``bytearray``)
        :param flags: the flags byte, bits of :attr:`frame_flags` (``extended``, ``remote``, ``error``, ``fd``,
            ``brs``, ``esi``; not ``own``, which only receivers see)
        :param timeout: as :meth:`send`'s
        :param dlc: a remote frame's requested length (default: ``len(data)``)
        :raises can.CanOperationError: as :meth:`send`, and for flags that are no frame's
        """
        self._send(arbitration_id, flags, len(data) if dlc is None else dlc, data, timeout)

    def recv_frame(self, timeout: Optional[float] = None) -> Optional[tuple[int, int, int, bytes, float]]:
        """:meth:`recv` without a ``can.Message``: the next frame as its fields, the same frames as
        :meth:`recv` gives (filters, wire time), the same counts in :attr:`stats`.

        :param timeout: seconds to wait at most (None: no limit)
        :returns: ``(arbitration_id, flags, dlc, data, timestamp)`` (``flags``: bits of :attr:`frame_flags`,
            ``own`` for this bus's own copy; ``dlc`` as python-can counts it; ``data`` bytes), or None on timeout
        :raises can.CanOperationError: as :meth:`recv`
        """
        if self._filters is None:
            return self._recv_raw(timeout)
        end = None if timeout is None else time.monotonic() + timeout
        while True:  # python-can's filter semantics, as BusABC.recv applies them
            frame = self._recv_raw(None if end is None else max(end - time.monotonic(), 0.0))
            if frame is None or self._matches_filters(wire.message(frame, self.channel)):
                return frame
            if end is not None and time.monotonic() >= end:
                return None

    def frame_message(self, frame: tuple[int, int, int, bytes, float]) -> can.Message:
        """The ``can.Message`` :meth:`recv` would have given for a frame :meth:`recv_frame` gave.

        :param frame: ``(arbitration_id, flags, dlc, data, timestamp)``
        :returns: the message, field for field (``channel`` this bus's, ``is_rx`` unless it is the own copy)
        """
        return wire.message(frame, self.channel)

    def _send(self, arbitration_id: int, flags: int, dlc: int, data: bytes, timeout: Optional[float]) -> None:
        """:meth:`send` and :meth:`send_frame`: the frame of these fields to every member."""
        if self._is_shutdown:
            raise can.CanOperationError("localbus: the bus is shut down")
        if self._state is BusState.PASSIVE:
            raise can.CanOperationError("localbus: the bus is in BusState.PASSIVE (listen only)")
        if type(flags) is not int or not 0 <= flags < wire.OWN:
            raise can.CanOperationError(f"localbus: flags {flags!r}: an int of the bits of frame_flags but own")
        if flags & wire.FD and not self._fd:
            raise can.CanOperationError("localbus: cannot send a CAN FD frame on a bus opened with fd=False")
        if self._schedule is not None and not flags & wire.ERROR:
            self._send_timed(arbitration_id, flags, dlc, data, timeout)
            return
        if self._hinted(0):
            self._refresh()
        try:
            datagram = wire.pack_frame(arbitration_id, flags, dlc, data, time.time())
        except (ValueError, TypeError, struct.error) as exc:
            raise can.CanOperationError(f"localbus: {exc}") from None
        if self._held:  # another thread may hand held frames over (a receive): one at a time
            with self._lock:
                self._catch_up()
                self._deliver(datagram, timeout)
        else:
            self._deliver(datagram, timeout)

    def _send_timed(self, arbitration_id: int, flags: int, dlc: int, data: bytes, timeout: Optional[float]) -> None:
        """:meth:`_send` with wire time: the frame goes to the members, then enters the channel's schedule as
        wanting the bus from when it went (a frame handed to a CAN controller: the cost of counting its bits
        and of the schedule is the emulation's, not the bus's), the schedule held all the while, so a frame
        that has the bus is in every member's queue before anyone can see that it has."""
        if self._hinted(0):
            self._refresh()
        try:
            wire.pack_frame(arbitration_id, flags, dlc, data, time.time())  # refuse what no bus carries first
            nominal, bits = bittime.wire_bits(_Fields(arbitration_id, flags, dlc, data))
        except (ValueError, TypeError, struct.error) as exc:
            raise can.CanOperationError(f"localbus: {exc}") from None
        wire_s = nominal / self.bitrate + bits / self.data_bitrate
        key = schedule.arbitration_key(arbitration_id, bool(flags & wire.EXTENDED), bool(flags & wire.REMOTE))
        with self._schedule.locked():
            try:
                seq = self._schedule.reserve()
            except schedule.BusQueueFull as exc:
                raise can.CanOperationError(f"localbus channel {self.channel}: {exc}") from None
            datagram = wire.pack_frame(arbitration_id, flags, dlc, data, time.time(), seq)
            with self._lock:
                if self._held:
                    self._catch_up()
                sent = time.monotonic()
                self._deliver(datagram, timeout)
            self._schedule.request(seq, key, wire_s, sent, self._sender)

    def _deliver(self, datagram: bytes, timeout: Optional[float]) -> None:
        held, overrun, sendto = self._held, self._overrun, self._sock.sendto
        gone: list[str] = []
        for member, address in self._targets:
            if overrun and member in overrun and not self._resume(member, address):
                continue
            data = datagram if address is not self._own else wire.own_copy(datagram)
            if held and member in held:  # frames wait for it already: this one after them
                self._hold(member, address, data, timeout)
                continue
            try:
                sendto(data, _DONTWAIT, address)
            except BlockingIOError:
                self._hold(member, address, data, timeout)
            except ConnectionRefusedError:  # closed or dead since we read the members
                gone.append(member)
            except OSError as exc:
                raise can.CanOperationError(f"localbus: send to member {member} failed: {exc}") from exc
        if gone:
            self._drop(gone)

    def _hold(self, member: str, address: bytes, data: bytes, timeout: Optional[float]) -> None:
        """Keep ``data`` for ``member`` (its queue is full) until it has room; the member may go ``timeout``
        (None: :attr:`send_timeout`) without taking a frame before it is overrun."""
        limit = self.send_timeout if timeout is None else _number("timeout", timeout, "seconds", math.inf)
        with self._lock:
            held = self._held.get(member)
            if held is None:
                held = self._held[member] = _Held(address)
            held.frames.append((limit, data))
            if limit <= 0.0 or len(held.frames) > HOLD_MAX:
                why = f"has had a full queue for {len(held.frames)} frames" if limit else "has a full queue (timeout 0)"
                self._overrun_member(member, len(held.frames), why)
            elif self._courier is None or not self._courier.is_alive():
                self._courier = threading.Thread(target=self._carry, name=f"localbus {self.member} courier",
                                                 daemon=True)
                self._courier.start()

    def _carry(self) -> None:
        """The courier thread, while frames are held: hands them over every :data:`CATCH_UP_S`, so a member
        gets them even while this bus neither sends nor receives."""
        while not self._is_shutdown:
            time.sleep(CATCH_UP_S)
            with self._lock:
                if self._is_shutdown or not self._held:
                    return
                self._catch_up()

    def _catch_up(self) -> None:
        """Hand the held frames to the members that have room now (never waits); overrun those that have
        taken none for longer than the oldest held frame allows.  Called with the lock held."""
        sendto, now = self._sock.sendto, time.monotonic()
        gone: list[str] = []
        for member, held in list(self._held.items()):
            frames, taken = held.frames, 0
            while frames:
                try:
                    sendto(frames[0][1], _DONTWAIT, held.address)
                except BlockingIOError:
                    if taken:
                        held.since = now
                    elif now - held.since > frames[0][0]:
                        self._overrun_member(member, len(frames), f"has not read for {frames[0][0]:g} s")
                    break
                except OSError:  # gone (ECONNREFUSED), or worse: the next send finds out
                    gone.append(member)
                    break
                frames.popleft()
                taken += 1
            else:
                del self._held[member]
        if gone:
            self._drop(gone)

    def _overrun_member(self, member: str, frames: int, why: str) -> None:
        """``member`` is behind for too long (``why``, for the warning): its ``frames`` held are undelivered,
        and so are later ones until it has room again (:meth:`_resume`)."""
        self._held.pop(member, None)
        self._count_undelivered(member, frames)
        self._overrun[member] = frames
        self._overrun_since[member] = time.monotonic()
        _log.warning("localbus channel %s: member %s %s: frames to it are dropped (counted in undelivered) until "
                     "it reads again", self.channel, member, why)

    def _count_undelivered(self, member: str, frames: int) -> None:
        self.undelivered += frames
        self.undelivered_to[member] = self.undelivered_to.get(member, 0) + frames

    def _resume(self, member: str, address: bytes) -> bool:
        """For an overrun member: whether it has room again (it then gets an error frame
        :data:`wire.RX_OVERFLOW` first, as a CAN controller signals an overrun); else the frame is
        counted as undelivered, and a member without room for :data:`EVICT_AFTER_S` is evicted."""
        try:
            self._sock.sendto(wire.pack(wire.RX_OVERFLOW, time.time()), _DONTWAIT, address)
        except BlockingIOError:
            self._overrun[member] += 1
            self._count_undelivered(member, 1)
            if time.monotonic() - self._overrun_since[member] > EVICT_AFTER_S:
                self._evict(member)
            return False
        except OSError:  # gone: the next send finds out
            return False
        self._overrun_since.pop(member)
        _log.warning("localbus channel %s: member %s reads again; %d frames were not delivered to it",
                     self.channel, member, self._overrun.pop(member))
        return True

    def _evict(self, member: str) -> None:
        """Send ``member`` nothing more (it stayed overrun for :data:`EVICT_AFTER_S`)."""
        self._overrun.pop(member)
        self._overrun_since.pop(member)
        self.evicted.append(member)
        self._set_peers(tuple(p for p in self._peers if p[0] != member))
        _log.warning("localbus channel %s: member %s has had no room for %g s: evicted (sent nothing more by this "
                     "bus; %d frames not delivered to it in all)", self.channel, member, EVICT_AFTER_S,
                     self.undelivered_to.get(member, 0))

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        """python-can's :meth:`BusABC.recv`; without filters on a CAN FD bus straight from the socket (no
        filter loop, no per-frame debug logging: a lock-step round trip is a few microseconds)."""
        if self._filters is not None or not self._fd:
            return super().recv(timeout)
        frame = self._recv_raw(timeout)
        return None if frame is None else wire.message(frame, self.channel)

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[can.Message], bool]:
        """python-can's: the next frame within ``timeout`` as a ``can.Message`` (:meth:`_recv_raw`)."""
        frame = self._recv_raw(timeout)
        return (None if frame is None else wire.message(frame, self.channel)), False

    def _recv_raw(self, timeout: Optional[float]) -> Optional[tuple[int, int, int, bytes, float]]:
        """The next frame within ``timeout`` (None: no limit), as its fields; datagrams that are no frame for
        this bus (refused, invalid, CAN FD on a classic bus) are counted and skipped within the same time."""
        if self._is_shutdown:
            raise can.CanOperationError("localbus: the bus is shut down")
        if self._schedule is not None:
            return self._recv_timed(timeout)
        end = time.monotonic() + timeout if timeout else None
        left = timeout
        while True:
            try:
                if self._ready(0) or (left != 0 and self._wait(left)):
                    datagram, ancillary, _, _ = self._sock.recvmsg(wire.MAX_DATAGRAM + 1, access.ANCILLARY_SIZE,
                                                                   _DONTWAIT)
                    frame = self._frame(datagram, ancillary)
                    if frame is not None:
                        return frame
            except BlockingIOError:  # another thread took it
                pass
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"localbus: receive failed: {exc}") from exc
            if end is not None:
                left = end - time.monotonic()
                if left <= 0.0:
                    return None
            elif left == 0:
                return None

    def _recv_timed(self, timeout: Optional[float]) -> Optional[tuple[int, int, int, bytes, float]]:
        """The next frame to end on the bus, once it has ended (the channel's schedule says when), within
        ``timeout``.

        Frames whose end is fixed wait in a heap by end, the others in a list (they end after every fixed
        one).  A frame's datagram is queued before its frame enters the schedule, so a read of the socket
        after the schedule fixed a frame has every frame before it on the bus: when that read brings nothing
        new, the heap's first frame is the next on the bus, handed out the moment it ends."""
        now = time.monotonic
        end = None if timeout is None else now() + timeout
        fixed, waiting = self._rx_fixed, self._rx
        recheck = 0.0  # when a frame not yet fixed may be: ask the schedule (at once for those of earlier calls)
        while True:
            try:
                new = False
                while self._ready(0):
                    datagram, ancillary, _, _ = self._sock.recvmsg(wire.MAX_DATAGRAM + 1, access.ANCILLARY_SIZE,
                                                                   _DONTWAIT)
                    frame = self._frame(datagram, ancillary)
                    if frame is not None:
                        waiting.append((wire.sequence(datagram), frame))
                        new = True
            except BlockingIOError:  # another thread took it
                pass
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"localbus: receive failed: {exc}") from exc
            if waiting and (new or now() >= recheck):
                still, recheck = [], math.inf
                for (seq, frame), (at, known) in zip(waiting, self._schedule.ends([seq for seq, _ in waiting])):
                    if known:
                        heapq.heappush(fixed, (at, seq, frame))
                    else:
                        still.append((seq, frame))
                        recheck = min(recheck, at)
                waiting[:] = still
                continue  # read the socket again: every frame before these on the bus is there now
            if fixed and fixed[0][0] <= now():
                return heapq.heappop(fixed)[2]
            deadline = fixed[0][0] if fixed else (recheck if waiting else None)
            if end is not None:
                if now() >= end:
                    return None
                deadline = end if deadline is None else min(deadline, end)
            self._sleep_until(deadline)

    def _sleep_until(self, deadline: Optional[float]) -> None:
        """Sleep until ``deadline`` (``time.monotonic()``; None: no limit) or a datagram is there: in
        ``select`` to :data:`DEADLINE_POLL_S` before it, then reading the clock until it is there (a bounded
        spin: a frame that ends meanwhile can only be the one waited for, whose datagram is here already)."""
        if deadline is None:
            select.select(self._rlist, (), ())
            return
        left = deadline - time.monotonic()
        if left > DEADLINE_POLL_S:
            select.select(self._rlist, (), (), left - DEADLINE_POLL_S)
            return
        now = time.monotonic
        while now() < deadline:  # at most DEADLINE_POLL_S: yielding here would lose the CPU for a time slice
            pass

    def _frame(self, datagram: bytes, ancillary: list) -> Optional[tuple[int, int, int, bytes, float]]:
        """The frame of a datagram received, as its fields (:func:`wire.unpack_frame`); None (counted) if its
        sender is no admitted user or it is no valid frame, None (not counted) for CAN FD on a classic bus."""
        if not ancillary or ancillary[0][2][4:8] not in self._admitted:  # SCM_CREDENTIALS, the only kind asked
            self.refused_datagrams += 1
            return None
        try:
            frame = wire.unpack_frame(datagram)
        except ValueError as exc:
            self.invalid += 1
            if self.invalid == 1:
                _log.warning("localbus channel %s: dropped a datagram (counted in stats): %s", self.channel, exc)
            return None
        if frame[1] & wire.FD and not self._fd:
            return None
        return frame

    def _wait(self, timeout: Optional[float]) -> bool:
        """Wait up to ``timeout`` seconds (None: no limit) for a datagram; whether one is there.  First poll
        for it (:mod:`.polling`, ``poll_us``), yielding the CPU between tries, then sleep in ``select``
        (a high-resolution timer: ``SO_RCVTIMEO`` would round up to the kernel's tick)."""
        spin = self._polling.now_s() if self._polling is not None else 0.0
        if timeout is not None:
            spin = min(spin, timeout)
        if spin > 0.0:
            now, ready, yield_ = time.perf_counter, self._ready, os.sched_yield
            end = now() + spin
            while now() < end:
                yield_()
                if ready(0):
                    return True
            if timeout is not None:
                timeout -= spin
                if timeout <= 0.0:
                    return False
        return bool(select.select(self._rlist, (), (), timeout)[0])

    def _apply_filters(self, filters: Optional[CanFilters]) -> None:
        self.kernel_filtered = kfilter.attach(self._sock, filters)

    def fileno(self) -> int:
        """The data socket: readable when a frame is waiting (for ``select``, ``asyncio``, can.Notifier);
        with wire time (``bitrate``) when a frame's datagram has come, which may be before the frame has ended
        on the bus: then wait in :meth:`recv` with a timeout."""
        return self._sock.fileno() if self._sock is not None else -1

    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state not in (BusState.ACTIVE, BusState.PASSIVE):
            raise ValueError(f"localbus: state must be BusState.ACTIVE or BusState.PASSIVE, got {new_state!r}")
        self._state = new_state

    def flush_tx_buffer(self) -> None:
        """Hand over the frames held for members whose queue was full, waiting for them up to the time each
        may be held, at most ``send_timeout`` (:data:`SEND_TIMEOUT_S` if that is infinite): members that keep
        up get them, the others are overrun."""
        stop = time.monotonic() + (self.send_timeout if math.isfinite(self.send_timeout) else SEND_TIMEOUT_S)
        while self._held:
            with self._lock:
                self._catch_up()
                if self._held and time.monotonic() >= stop:
                    for member, held in list(self._held.items()):
                        self._overrun_member(member, len(held.frames), "had not read when this bus shut down")
            if self._held:
                time.sleep(CATCH_UP_S)

    def shutdown(self) -> None:
        """Leave the bus: the frames held handed over (:meth:`flush_tx_buffer`), the data socket closed (no
        member sends to it any more), then a ``BYE`` hint to every other member."""
        if self._is_shutdown:
            return
        try:
            self.flush_tx_buffer()
        except Exception:  # noqa: BLE001 -- the interpreter exiting (__del__): shutdown never raises
            pass
        super().shutdown()
        if self._sock is not None:
            self._sock.close()
        if self._schedule is not None:
            try:  # the last member leaves: the schedule's file goes too (localbus leaves no files behind)
                if not [m for m, _ in members.members(self.channel) if m != self.member]:
                    os.unlink(self._schedule.path)
            except Exception:  # noqa: BLE001 -- no netlink, or the interpreter exiting (__del__)
                pass
        if self.receive:
            bye = wire.membership(wire.BYE, self.member)
            try:
                for member, uid in members.controls(self.channel):
                    if member != self.member and uid in self.uids and members.MEMBER_RE.fullmatch(member):
                        self._hint(bye, member)
            except Exception:  # noqa: BLE001 -- no netlink, or the interpreter exiting (__del__): the others
                pass           # find out at their next send (ECONNREFUSED); shutdown never raises
        self._close_sockets()

    def _close_sockets(self) -> None:
        for sock in (self._sock, self._ctl, self._claim):
            if sock is not None:
                sock.close()
        if getattr(self, "_schedule", None) is not None:
            self._schedule.close()
        if self._polling is not None:
            self._polling.close()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """Every channel with a member of this user now (this network namespace)."""
        try:
            return [{"interface": "localbus", "channel": c} for c in members.channels(access.allowed_uids(None))]
        except OSError:
            return []


class _Fields:
    """The fields of a ``can.Message`` that :func:`bittime.wire_bits` reads, of a frame given as its fields."""

    __slots__ = ("arbitration_id", "data", "dlc", "is_extended_id", "is_remote_frame", "is_fd", "bitrate_switch",
                 "error_state_indicator")

    def __init__(self, arbitration_id: int, flags: int, dlc: int, data: bytes):
        self.arbitration_id, self.data, self.dlc = arbitration_id, data, dlc
        self.is_extended_id, self.is_remote_frame, _, self.is_fd, self.bitrate_switch, self.error_state_indicator = \
            (bool(flags & b) for b in wire.FLAGS[:6])


class _Held:
    """The frames held for one member: its address, (time it may go without taking one [s], datagram) in
    order, and when it last took one (or the first was held)."""

    __slots__ = ("address", "frames", "since")

    def __init__(self, address: bytes):
        self.address, self.frames, self.since = address, deque(), time.monotonic()


def _max_dgram_qlen() -> int:
    """How many datagrams the kernel queues per socket, less one (``net.unix.max_dgram_qlen``; 10 if unread)."""
    try:
        with open("/proc/sys/net/unix/max_dgram_qlen", encoding="ascii") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 10


MAX_DGRAM_QLEN = _max_dgram_qlen()


def _rate(name: str, value: Any) -> float:
    """``value`` as a bit rate, a finite number > 0 [bit/s]; ValueError naming ``name`` otherwise."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not 0.0 < x < math.inf or isinstance(value, bool):
        raise ValueError(f"localbus: {name} must be a number of bit/s > 0, got {value!r}")
    return x


def _number(name: str, value: Any, unit: str, high: float) -> float:
    """``value`` as a float within 0..``high``; ValueError naming ``name`` and the range otherwise."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not 0.0 <= x <= high or isinstance(value, bool):
        span = ">= 0 (inf: for ever)" if math.isinf(high) else f"within 0..{high:g}"
        raise ValueError(f"localbus: {name} must be {unit} {span}, got {value!r}")
    return x
