"""``LocalBus``: a CAN bus between the processes of one Linux host, serverless and lossless.

A channel name is a bus; every bus instance opened on it is a member.  Each member has a datagram socket in
the abstract namespace (:mod:`.members`); a frame sent is one datagram (:mod:`.wire`) written to every
other member's socket, in one ``sendto`` each, stamped with the sender's ``time.time()``.

Lossless: the kernel queues at most ``net.unix.max_dgram_qlen`` + 1 datagrams (11 by default) per
receiving socket; a sender whose peer is full waits for it to read (back-pressure, in the kernel), up to
``send_timeout``.  A member that has not read for that long is *overrun*: the frame has gone to every
other member, the sender counts it in :attr:`LocalBus.undelivered` and logs a warning, later frames to
that member are counted at once (no more waiting), and when it has room again it first gets an error frame
(``CAN_ERR_CRTL_RX_OVERFLOW``, as SocketCAN reports an overflow) and a warning says how many it missed.
Never a silent loss.

Membership: a member binds its sockets first, then reads the members from the kernel and sends every bus
on the channel a hint (``HELLO``) to its control socket.  Before every send a member checks its control
socket (one ``poll``, no wait); when a hint is there it reads the members from the kernel again.  So a frame sent
after a member's constructor returned reaches it, also when two members join at once (each binds before
it reads: the later one sees the earlier, or both see each other).  A member that shuts down closes its
data socket, then sends ``BYE`` hints; one that dies (``kill -9``) is gone with its process: a send to it
fails with ``ECONNREFUSED`` and drops it.  A send-only bus (``receive=False``) binds no data socket: it is
no member anyone sends to, and it learns of members by the same hints.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import struct
import sys
import time
from typing import Any, Optional

import can
from can import BusABC, BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from . import kfilter, members, wire
from .polling import Polling

DEFAULT_CHANNEL = "default"
# How long a send waits for a member whose queue is full before that member is overrun [s]: far longer than
# any reader's normal pause (a scheduling delay, a log file flushed), short enough that a stopped reader (a
# logger suspended with Ctrl-Z) is reported instead of stalling the bus for ever.
SEND_TIMEOUT_S = 1.0
POLL_US_MAX = 1e6  # poll_us: beyond a second it is a busy loop, not a poll before sleeping
_TIMEVAL = struct.Struct("@ll")
_DONTWAIT = socket.MSG_DONTWAIT
OWN_COPY = "(own copy)"  # the member name of this bus's own copies (receive_own_messages)
_log = logging.getLogger("can.localbus")


class LocalBus(BusABC):
    """A python-can bus between processes of this host over abstract AF_UNIX datagram sockets (Linux).

    :param channel: the bus: any name of :data:`can_localbus.members.CHANNEL_RULE`; every bus opened with
        it, in any process of this host (and network namespace), is on the same bus.
    :param receive_own_messages: also receive the frames this bus sends (``is_rx = False``).
    :param receive: ``False`` for a bus that only sends (``can.player``, a frame injector): it is no member
        the others send to, so it never fills up (and :meth:`recv` never returns a frame).
    :param fd: CAN FD (default); with ``False`` sending an FD frame raises and FD frames are not received.
    :param poll_us: how long a receive polls for a frame before it sleeps [µs] (default 0: sleep at once),
        paused while the process waits for a CPU (:mod:`can_localbus.polling`): for a peer that answers
        within microseconds, on a virtual machine whose idle CPU wakes slowly.
    :param send_timeout: how long [s] :meth:`send` waits for a member whose receive queue is full when
        called with ``timeout=None`` before that member is overrun (``inf``: for ever, pure back-pressure).
    :param state: :attr:`BusState.ACTIVE`, or :attr:`BusState.PASSIVE` (listen only: sending raises).
    :param can_filters: python-can filters, applied in the kernel (a socket filter) and again in software.
    :param kwargs: python-can's common options (``bitrate``, ``data_bitrate``, ``timing``...): accepted, and
        meaningless here (no bit timing on a local bus).
    """

    def __init__(self, channel: str = DEFAULT_CHANNEL, receive_own_messages: bool = False, fd: bool = True,
                 send_timeout: float = SEND_TIMEOUT_S, receive: bool = True, poll_us: float = 0.0,
                 state: BusState = BusState.ACTIVE,
                 can_filters: Optional[CanFilters] = None, **kwargs: Any) -> None:
        if not sys.platform.startswith("linux"):
            raise can.CanInterfaceNotImplementedError("localbus needs Linux (abstract AF_UNIX sockets)")
        self.channel = members.check_channel(channel)
        self.send_timeout = _number("send_timeout", send_timeout, "seconds", math.inf)
        poll_us = _number("poll_us", poll_us, "microseconds", POLL_US_MAX)
        self.receive_own_messages = bool(receive_own_messages)
        self.receive = bool(receive)
        if self.receive_own_messages and not self.receive:
            raise ValueError("localbus: receive_own_messages needs receive=True")
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        self._state = BusState.ACTIVE
        self.state = state
        self._polling = Polling(poll_us) if poll_us > 0 else None
        self.undelivered = 0
        self._ctl = self._sock = None
        self._peers: tuple[tuple[str, bytes], ...] = ()
        self._targets = self._peers  # the peers, and this bus itself with receive_own_messages
        self._overrun: dict[str, int] = {}  # member -> frames not delivered to it since it was overrun
        self.member = ""
        self.kernel_filtered = False  # whether the receive filters run in the kernel (see kfilter)
        try:
            self._open()
        except OSError as exc:
            self._close_sockets()
            raise can.CanInitializationError(f"localbus channel {self.channel}: {exc}") from exc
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
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.settimeout(None)  # blocking: waits happen in the kernel (select, SO_SNDTIMEO)
        self._own = members.data_address(self.channel, self.member)
        if self.receive:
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
            for member in members.controls(self.channel):
                if member != self.member:
                    self._hint(hello, member)

    def _read_members(self) -> None:
        """The other members, as the kernel lists them now."""
        self._set_peers(tuple((m, members.data_address(self.channel, m)) for m in members.members(self.channel)
                              if m != self.member))

    def _hint(self, datagram: bytes, member: str) -> None:
        try:
            self._ctl.sendto(datagram, _DONTWAIT, members.control_address(self.channel, member))
        except OSError:
            # gone (ECONNREFUSED), or its control queue is full (EAGAIN): it has hints to read already and
            # reads the members from the kernel when it does, which lists this member
            pass

    def _refresh(self) -> None:
        """Read every pending hint, then the members from the kernel (a member hints after it bound)."""
        while True:
            try:
                self._ctl.recv(256, _DONTWAIT)
            except OSError:  # BlockingIOError: read them all
                break
        self._read_members()

    def _drop(self, gone: list[str]) -> None:
        self._set_peers(tuple(p for p in self._peers if p[0] not in gone))
        for member in gone:
            self._overrun.pop(member, None)

    def _set_peers(self, peers: tuple[tuple[str, bytes], ...]) -> None:
        self._peers = peers
        self._targets = peers + ((OWN_COPY, self._own),) if self.receive_own_messages else peers

    @property
    def peers(self) -> list[str]:
        """The other members this bus currently sends to (their member names)."""
        return [m for m, _ in self._peers]

    # -- python-can ------------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """Write ``msg`` to every member (back-pressure: a member whose queue is full is waited for, up to
        ``timeout`` seconds in all, None: :attr:`send_timeout`).  A member still full then is *overrun*
        (see :attr:`undelivered`); the frame has gone to every other member.  Raises
        :class:`can.CanOperationError` only for this bus's own faults (shut down, passive, a frame that
        cannot be sent)."""
        if self._is_shutdown:
            raise can.CanOperationError("localbus: the bus is shut down")
        if self._state is BusState.PASSIVE:
            raise can.CanOperationError("localbus: the bus is in BusState.PASSIVE (listen only)")
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("localbus: cannot send a CAN FD frame on a bus opened with fd=False")
        if self._hinted(0):
            self._refresh()
        try:
            datagram = wire.pack(msg, time.time())
        except ValueError as exc:
            raise can.CanOperationError(f"localbus: {exc}") from None
        sendto, overrun = self._sock.sendto, self._overrun
        full: list[tuple[str, bytes]] = []
        gone: list[str] = []
        for member, address in self._targets:
            if overrun and member in overrun and not self._resume(member, address):
                continue
            try:
                sendto(datagram if address is not self._own else wire.own_copy(datagram), _DONTWAIT, address)
            except BlockingIOError:
                full.append((member, address))
            except ConnectionRefusedError:  # closed or dead since we read the members
                gone.append(member)
            except OSError as exc:
                raise can.CanOperationError(f"localbus: send to member {member} failed: {exc}") from exc
        if full:
            gone += self._wait_for(datagram, full, self.send_timeout if timeout is None else timeout)
        if gone:
            self._drop(gone)

    def _wait_for(self, datagram: bytes, full: list[tuple[str, bytes]], timeout: float) -> list[str]:
        """Send ``datagram`` to the members whose queue was full, each waited for (in the kernel, until it
        reads) within ``timeout`` seconds from now in all; those still full then are overrun.  Returns the
        members found gone."""
        deadline = time.monotonic() + _number("timeout", timeout, "seconds", math.inf)
        gone: list[str] = []
        sock = self._sock
        for member, address in full:
            data = wire.own_copy(datagram) if address is self._own else datagram
            left = deadline - time.monotonic()
            try:
                if left <= 0.0:
                    sock.sendto(data, _DONTWAIT, address)
                else:
                    sec, usec = (0, 0) if math.isinf(left) else (int(left), max(int(left % 1 * 1e6), 1))
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, _TIMEVAL.pack(sec, usec))
                    sock.sendto(data, address)
            except BlockingIOError:  # still full at the deadline (SO_SNDTIMEO expired: EAGAIN)
                self._overrun[member] = 1
                self.undelivered += 1
                _log.warning("localbus channel %s: member %s has not read for %g s, its queue is full: frames "
                             "to it are dropped (counted in undelivered) until it reads again", self.channel,
                             member, timeout)
            except ConnectionRefusedError:
                gone.append(member)
            except OSError as exc:
                raise can.CanOperationError(f"localbus: send to member {member} failed: {exc}") from exc
        return gone

    def _resume(self, member: str, address: bytes) -> bool:
        """For an overrun member: whether it has room again (it then gets an error frame
        :data:`wire.RX_OVERFLOW` first, as a CAN controller signals an overrun); else the frame is
        counted as undelivered."""
        try:
            self._sock.sendto(wire.pack(wire.RX_OVERFLOW, time.time()), _DONTWAIT, address)
        except BlockingIOError:
            self._overrun[member] += 1
            self.undelivered += 1
            return False
        except OSError:  # gone: the next send finds out
            return False
        _log.warning("localbus channel %s: member %s reads again; %d frames were not delivered to it",
                     self.channel, member, self._overrun.pop(member))
        return True

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        """python-can's :meth:`BusABC.recv`; without filters on a CAN FD bus straight from the socket (no
        filter loop, no per-frame debug logging: a lock-step round trip is a few microseconds)."""
        if self._filters is not None or not self._fd:
            return super().recv(timeout)
        while True:
            msg, _ = self._recv_internal(timeout)
            if msg is not None or timeout is not None:
                return msg

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[can.Message], bool]:
        if self._is_shutdown:
            raise can.CanOperationError("localbus: the bus is shut down")
        try:
            if not self._ready(0) and (timeout == 0 or not self._wait(timeout)):
                return None, False
            datagram = self._sock.recv(wire.MAX_DATAGRAM + 1, _DONTWAIT)
        except BlockingIOError:  # nothing (timeout 0), or another thread took it
            return None, False
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"localbus: receive failed: {exc}") from exc
        msg = wire.unpack(datagram, self.channel)
        if msg.is_fd and not self._fd:
            return None, False
        return msg, False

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
        """The data socket: readable when a frame is waiting (for ``select``, ``asyncio``, can.Notifier)."""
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
        """Nothing to flush: a send returns when every member has the frame queued."""

    def shutdown(self) -> None:
        """Leave the bus: the data socket closed first (no member sends to it any more), then a ``BYE``
        hint to every other member."""
        if self._is_shutdown:
            return
        super().shutdown()
        if self._sock is not None:
            self._sock.close()
        if self.receive:
            bye = wire.membership(wire.BYE, self.member)
            try:
                for member in members.controls(self.channel):
                    if member != self.member:
                        self._hint(bye, member)
            except Exception:  # noqa: BLE001 -- no /proc, or the interpreter exiting (__del__): the others
                pass           # find out at their next send (ECONNREFUSED); shutdown never raises
        self._close_sockets()

    def _close_sockets(self) -> None:
        for sock in (self._sock, self._ctl):
            if sock is not None:
                sock.close()
        if self._polling is not None:
            self._polling.close()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """Every channel with a member now (this network namespace)."""
        try:
            return [{"interface": "localbus", "channel": c} for c in members.channels()]
        except OSError:
            return []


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
