"""Opening the bus, the python-can way, with the project's safe embedded default.

Bus options come from python-can's own ``can.cli.add_bus_arguments`` (``-i/--interface``, ``-c/--channel``,
``--bus-kwargs``...), then from python-can's configuration files and ``CAN_*`` environment variables, as
``can.Bus`` reads them.  Only when none of those names an interface is the embedded default used:
``udp_multicast`` on the IPv4 group below with ``hop_limit=0``, so no frame leaves the machine and no root
or kernel module is needed.  Whatever names ``udp_multicast``, a missing hop limit is set to 0, never left
at python-can's default of 1 (which sends every frame onto the network).

A ``udp_multicast`` bus opened here is python-can's own ``UdpMulticastBus`` (same sockets, same msgpack
datagrams: wire-compatible with any other python-can process on the group) with a faster send/receive
path, :class:`FastUdpMulticastBus` (see there): the node's own frames are dropped in the kernel instead of
being looped back to it, and a receive first polls the socket for ``spin_us`` microseconds (bus keyword
``spin_us``, default :data:`DEFAULT_SPIN_US`; 0 blocks at once, as python-can does) before it sleeps.
``--bus-kwargs accelerate=False`` opens the plain python-can bus.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import random
import select
import socket
import struct
import sys
import time
from typing import Any, Optional

import can
import can.cli
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

EMBEDDED_INTERFACE = "udp_multicast"
EMBEDDED_CHANNEL = UdpMulticastBus.DEFAULT_GROUP_IPv4
SAFE_HOP_LIMIT = 0  # datagrams stay on this host
# Receive polling before sleeping [us].  In lock-step the peer answers within ~20-100 us; sleeping in
# select() and being woken costs more than that on a VM (idle exit, IPI, cold caches: measured, see
# BENCHMARKS.md), so a receive polls this long first.  Bounded, and yields the CPU to any runnable task.
DEFAULT_SPIN_US = 300.0
# Polling only pays while this process has a CPU to itself.  Every CONTENTION_CHECK_S the bus reads how long
# the process was runnable but not running (/proc/thread-self/schedstat); above CONTENTION_HIGH of the wall
# time it stops polling (other tasks want the CPU: a second loop, a test run), below CONTENTION_LOW it
# polls again.
CONTENTION_CHECK_S = 0.02
CONTENTION_HIGH, CONTENTION_LOW = 0.15, 0.05
# Our keyword arguments, taken out before python-can sees the configuration.
FAST_KWARGS = ("spin_us", "accelerate")


class BusError(Exception):
    """The bus could not be opened; the message is one line."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's bus options (same flags as ``python -m can.logger`` and ``cantools monitor``)."""
    can.cli.add_bus_arguments(parser, group_title="bus (python-can options; default: embedded "
                                                  "udp_multicast, hop_limit=0)")


def bus_config(namespace: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments ``can.Bus`` will get, after defaults; config files still fill the rest."""
    explicit: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "can_filters"):
        if key in namespace:
            explicit[key] = getattr(namespace, key)
    explicit.update(getattr(namespace, "bus_kwargs", {}) or {})
    file_config = configured()
    cfg: dict[str, Any] = {"fd": True}  # the contract is CAN FD
    if "interface" not in explicit and not file_config.get("interface"):
        cfg.update(interface=EMBEDDED_INTERFACE, channel=EMBEDDED_CHANNEL)
    cfg.update(explicit)
    interface = cfg.get("interface") or file_config.get("interface")
    if interface == EMBEDDED_INTERFACE and "hop_limit" not in cfg and "hop_limit" not in file_config:
        cfg["hop_limit"] = SAFE_HOP_LIMIT
    return cfg


def configured() -> dict[str, Any]:
    """What python-can's own configuration gives (``can.rc``, ``CAN_*`` environment, config files), in its
    order of precedence, without the defaults ``can.Bus`` adds."""
    merged: dict[str, Any] = {}
    for source in (can.rc, can.util.load_environment_config(), can.util.load_file_config()):
        source = dict(source)
        if "bustype" in source and not source.get("interface"):
            source["interface"] = source.pop("bustype")
        for key, value in source.items():
            merged.setdefault(key, value)
    return merged


def open_bus_config(cfg: dict[str, Any]) -> can.BusABC:
    """``can.Bus(**cfg)``; a ``udp_multicast`` bus gets the fast path (:func:`accelerate`) unless
    ``accelerate=False``."""
    cfg = dict(cfg)
    fast = {k: cfg.pop(k) for k in FAST_KWARGS if k in cfg}
    try:
        bus = can.Bus(**cfg)
    except Exception as exc:  # python-can raises many types (CanError, OSError, ImportError, ValueError)
        raise BusError(f"cannot open bus {describe(cfg)}: {_one_line(exc)}") from None
    if fast.get("accelerate", True) not in (False, 0, "false", "False", "0"):
        try:
            spin = float(fast.get("spin_us", DEFAULT_SPIN_US))
        except (TypeError, ValueError):
            bus.shutdown()
            raise BusError(f"bus keyword spin_us: expected microseconds, got {fast['spin_us']!r}") from None
        accelerate(bus, spin)
    return bus


def accelerate(bus: can.BusABC, spin_us: float = DEFAULT_SPIN_US) -> can.BusABC:
    """Give a python-can ``UdpMulticastBus`` the fast path of :class:`FastUdpMulticastBus`, in place
    (other buses are returned unchanged)."""
    if type(bus) is UdpMulticastBus and hasattr(getattr(bus, "_multicast", None), "_socket"):
        bus.__class__ = FastUdpMulticastBus
        bus._setup_fast(spin_us)
    return bus


# Classic BPF (SO_ATTACH_FILTER) dropping the datagrams this node sent itself: UDP source port == the
# node's send socket's port and destination port == the bus port.  A UDP socket filter sees the UDP
# header at offset 0; checking both ports makes a wrong offset harmless (nothing would match).
_SO_ATTACH_FILTER = 26
_BPF_LD_H_ABS, _BPF_JEQ_K, _BPF_RET_K = 0x28, 0x15, 0x06


def _echo_filter(own_port: int, bus_port: int) -> tuple[bytes, Any]:
    prog = [(_BPF_LD_H_ABS, 0, 0, 0), (_BPF_JEQ_K, 0, 3, own_port),
            (_BPF_LD_H_ABS, 0, 0, 2), (_BPF_JEQ_K, 0, 1, bus_port),
            (_BPF_RET_K, 0, 0, 0),            # our own frame: drop
            (_BPF_RET_K, 0, 0, 0xFFFFFFFF)]   # anything else: keep whole
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
    return struct.pack("HL", len(prog), ctypes.addressof(code)), code


class FastUdpMulticastBus(UdpMulticastBus):
    """python-can's ``UdpMulticastBus`` with a faster path (same group, port, datagram format).

    - **No echoes.**  IP multicast loops every datagram back to all group members on the host, the sender
      included, so a stock node receives (wakes up for, unpacks, drops) each of its own frames.  Here frames
      are sent from a second socket bound to an ephemeral port, and a kernel socket filter on the receive
      socket drops datagrams from that port: the node never sees its own frames.  (Linux only; elsewhere,
      or if the filter cannot be attached, frames are sent as python-can does and the echoes are dropped by
      :class:`hrg_wire.port.Port` as before.)
    - **Poll, then sleep.**  :meth:`recv` first tries the socket without blocking for up to ``spin_us``
      (yielding the CPU between tries), and only then sleeps in ``select`` for the rest of the timeout.
      Polling is suspended while the process waits for a CPU more than :data:`CONTENTION_HIGH` of the
      time (Linux schedstat), so parallel runs and other jobs on the host are not starved.
    - **No per-frame overhead** of ``BusABC.recv`` (filter loop, debug logging) when no filters are set.
    """

    def _setup_fast(self, spin_us: float) -> None:
        mc = self._multicast
        self._rx = mc._socket
        self._tx = self._rx
        self._dest = mc._send_destination
        self._spin_max = self._spin_s = max(float(spin_us), 0.0) * 1e-6
        self.spin_suspended = 0  # contention checks that suspended polling
        self._stat = None
        if self._spin_max > 0.0:
            for path in ("/proc/thread-self/schedstat", "/proc/self/schedstat"):
                try:
                    self._stat = open(path, "rb", buffering=0)
                    self._stat_last = (time.perf_counter(), self._runqueue_wait_s())
                    break
                except (OSError, ValueError, IndexError):
                    self._stat = None
            self._stat_next = time.perf_counter() + CONTENTION_CHECK_S
        self._max_buffer = mc.max_buffer
        self._anc_size = mc.received_ancillary_buffer_size if mc.timestamp_nanosecond else 0
        self._tx_timeout: Optional[float] = None
        self._filter_code = None
        self.echo_filtered = False
        if not sys.platform.startswith("linux"):
            return
        tx = socket.socket(self._rx.family, socket.SOCK_DGRAM)
        try:
            hops = struct.pack("@I", mc.hop_limit)
            if self._rx.family == socket.AF_INET:
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
                tx.bind(("", 0))
            else:
                tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
                tx.bind(("::", 0))
            prog, self._filter_code = _echo_filter(tx.getsockname()[1], mc.port)
            self._rx.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, prog)
        except OSError:
            tx.close()
            return
        self._tx = tx
        self.echo_filtered = True

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if not msg.is_fd or self._can_protocol is can.CanProtocol.CAN_FD:
            data = pack_message(msg)
            if timeout != self._tx_timeout:
                self._tx_timeout = timeout
                self._tx.settimeout(timeout)
            try:
                if self._tx.sendto(data, self._dest) < len(data):
                    raise can.CanTimeoutError()
            except TimeoutError:
                raise can.CanTimeoutError() from None
            except OSError as error:
                raise can.CanOperationError("failed to send via socket") from error
            return
        super().send(msg, timeout)  # raises: FD frame on a bus without FD

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        if self._filters is not None or self._can_protocol is not can.CanProtocol.CAN_FD:
            return super().recv(timeout)
        msg, _ = self._recv_internal(timeout)
        return msg

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[can.Message], bool]:
        got = self._read(timeout)
        if got is None:
            return None, False
        data, timestamp = got
        try:
            msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exception:
            raise can.CanOperationError("could not unpack received message") from exception
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            return None, False
        return msg, False

    def _read(self, timeout: Optional[float]) -> Optional[tuple[bytes, float]]:
        """One datagram and its receive time, or None after ``timeout`` seconds (None: no limit)."""
        sock = self._rx
        try:
            return self._take(sock.recvmsg(self._max_buffer, self._anc_size, socket.MSG_DONTWAIT))
        except BlockingIOError:
            pass
        except OSError as exc:
            raise can.CanOperationError(f"Failed to read IP/UDP socket: {exc}") from exc
        if self._stat is not None and time.perf_counter() >= self._stat_next:
            self._check_contention()
        spin = self._spin_s if timeout is None else min(self._spin_s, timeout)
        if spin > 0.0:
            now = time.perf_counter
            end = now() + spin
            recvmsg, flags, yield_ = sock.recvmsg, socket.MSG_DONTWAIT, os.sched_yield
            while now() < end:
                yield_()
                try:
                    return self._take(recvmsg(self._max_buffer, self._anc_size, flags))
                except BlockingIOError:
                    continue
                except OSError as exc:
                    raise can.CanOperationError(f"Failed to read IP/UDP socket: {exc}") from exc
            if timeout is not None:
                timeout = max(timeout - spin, 0.0)
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except OSError as exc:
                raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
            if not ready:
                return None
            try:
                return self._take(sock.recvmsg(self._max_buffer, self._anc_size, socket.MSG_DONTWAIT))
            except BlockingIOError:  # readable, then not (a datagram dropped on checksum): wait on
                if end is not None:
                    timeout = end - time.monotonic()
                    if timeout <= 0.0:
                        return None
            except OSError as exc:
                raise can.CanOperationError(f"Failed to read IP/UDP socket: {exc}") from exc

    def _runqueue_wait_s(self) -> float:
        self._stat.seek(0)
        return int(self._stat.read().split()[1]) * 1e-9

    def _check_contention(self) -> None:
        try:
            now, wait = time.perf_counter(), self._runqueue_wait_s()
        except (OSError, ValueError, IndexError):
            self._stat = None
            return
        t0, w0 = self._stat_last
        self._stat_last = (now, wait)
        self._stat_next = now + CONTENTION_CHECK_S
        share = (wait - w0) / (now - t0) if now > t0 else 0.0
        if share > CONTENTION_HIGH and self._spin_s:
            self._spin_s = 0.0
            self.spin_suspended += 1
        elif share < CONTENTION_LOW:
            self._spin_s = self._spin_max

    def _take(self, got: tuple[bytes, list, int, Any]) -> tuple[bytes, float]:
        data, ancillary, _, _ = got
        if self._anc_size:
            if len(ancillary) != 1:
                raise can.CanOperationError("Only requested a single extra field but got a different amount")
            level, kind, cmsg = ancillary[0]
            if level != socket.SOL_SOCKET or kind != _SO_TIMESTAMPNS:
                raise can.CanOperationError("received control message type that was not requested")
            seconds, nanoseconds = _TIMESPEC.unpack(cmsg)
            return data, seconds + nanoseconds * 1.0e-9
        return data, time.time()

    def shutdown(self) -> None:
        super().shutdown()
        if getattr(self, "_stat", None) is not None:
            self._stat.close()
            self._stat = None
        if getattr(self, "_tx", None) is not None and self._tx is not self._rx:
            try:
                self._tx.close()
            except OSError:
                pass


_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")


def describe(cfg: dict[str, Any]) -> str:
    parts = [f"{k}={v}" for k, v in cfg.items() if k not in ("can_filters",)]
    return "(" + ", ".join(parts) + ")"


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def free_udp_port() -> int:
    """A UDP port no socket on this host is bound to right now, for a run's private multicast bus."""
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randint(20000, 60999)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("", port))
            except OSError:
                continue
            return port
    raise BusError("no free UDP port found for the run's bus")


# -- checking a bus configuration before anything opens it ------------------------------------------------
# Keys that python-can's configuration handling (can.util.load_config / _create_bus_config, can.Bus) takes
# for every interface, besides the backend class's own __init__ parameters and the bit-timing keys of
# can.typechecking.BitTimingDict / BitTimingFdDict (read from python-can below).
COMMON_BUS_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "can_filters", "state",
                   "receive_own_messages", "auto_reset")
# Integer bus keywords whose range the protocol fixes: a UDP port is 16 bits and python-can's own check
# (can.util._create_bus_config: 0 < port < 65535) refuses 0 and 65535; the IPv4 TTL / IPv6 hop limit is
# one byte.
BUS_KWARG_RANGES: dict[str, tuple[int, int]] = {"port": (1, 65534), "hop_limit": (0, 255)}
# spin_us (ours): poll at most this long before sleeping; beyond 1 s it is a busy loop, not a poll.
SPIN_US_MAX = 1e6


def effective_bus_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """What ``can.Bus(**cfg)`` will see: ``cfg`` over python-can's configuration (``can.rc``, ``CAN_*``
    environment, config files), merged in python-can's order (the given keys first)."""
    merged = dict(cfg)
    for key, value in configured().items():
        merged.setdefault(key, value)
    return merged


def _bit_timing_keys() -> tuple[str, ...]:
    keys: list[str] = []
    for name in ("BitTimingDict", "BitTimingFdDict"):
        keys += list(getattr(getattr(can.typechecking, name, None), "__annotations__", {}))
    return tuple(keys)


def _kwargs_read_in(cls: type) -> tuple[set[str], bool]:
    """Names a backend reads from ``**kwargs`` in its ``__init__`` (``kwargs.get("x")``, ``kwargs["x"]``,
    ``kwargs.pop("x")``), over its classes up to BusABC: keys it accepts without naming them; and whether
    that list is complete (False where it also reads keys by computed names, ``kwargs[key]``, ``in kwargs``,
    or its source cannot be read: then unknown keys cannot be told from known ones)."""
    import inspect
    import re
    names: set[str] = set()
    complete = True
    literal = re.compile(r"""kwargs(?:\.get|\.pop|\.setdefault)?\s*[\[(]\s*["'](\w+)["']""")
    computed = re.compile(r"""kwargs\[\s*[^"'\s]|kwargs\.(?:get|pop)\(\s*[^"'\s)]|\bin\s+kwargs\b|kwargs\.(?:items|keys)\(""")
    for klass in cls.__mro__:
        if klass is can.BusABC or klass is object:
            break
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            source = inspect.getsource(init)
        except (OSError, TypeError):
            complete = False
            continue
        names.update(literal.findall(source))
        complete = complete and not computed.search(source)
    return names, complete


def bus_class(interface: Any) -> type:
    """The python-can class of ``interface``, imported; :class:`BusError` if unknown or not importable."""
    from can.interface import _get_class_for_interface
    from can.interfaces import BACKENDS
    if not isinstance(interface, str) or interface not in BACKENDS:
        raise BusError(f"interface {interface!r} is not one of python-can's: {', '.join(sorted(BACKENDS))}")
    with _quiet_can_logging():  # backends log a warning at import when their driver is missing
        try:
            return _get_class_for_interface(interface)
        except Exception as exc:  # CanInterfaceNotImplementedError: a missing driver or extra
            raise BusError(f"interface {interface}: {_one_line(exc)}") from None


class _quiet_can_logging:
    """Within: python-can's log records are kept, not printed (an error is one line: ours)."""

    def __enter__(self):
        import logging

        class Keep(logging.Handler):
            def emit(self, record):  # noqa: D102
                pass

        self._log, self._handler = logging.getLogger("can"), Keep()
        self._propagate = self._log.propagate
        self._log.addHandler(self._handler)
        self._log.propagate = False
        return self

    def __exit__(self, *exc):
        self._log.removeHandler(self._handler)
        self._log.propagate = self._propagate
        return False


def probe_bus(cfg: dict[str, Any]) -> None:
    """Open the bus of ``cfg`` and shut it down at once: a driver, device or permission problem of a
    hardware interface becomes one :class:`BusError` line before any node starts."""
    with _quiet_can_logging():
        open_bus_config(cfg).shutdown()


def accepted_bus_keys(interface: str) -> dict[str, Any]:
    """Keyword -> its ``__init__`` parameter (``inspect.Parameter``, or None where python-can's common
    handling or the backend's ``**kwargs`` takes it) for every key a bus of ``interface`` accepts."""
    import inspect
    cls = bus_class(interface)
    read, _ = _kwargs_read_in(cls)
    keys: dict[str, Any] = {k: None for k in (*COMMON_BUS_KEYS, *_bit_timing_keys(), *read)}
    try:
        params = inspect.signature(cls.__init__).parameters
    except (TypeError, ValueError):
        params = {}
    for name, p in list(params.items())[1:]:  # skip self
        if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            keys[name] = p
    if interface == EMBEDDED_INTERFACE:
        keys.update({k: None for k in FAST_KWARGS})
    return keys


def _expected_type(p: Any) -> type | None:
    """int, float, bool or str where the parameter's annotation or default says so plainly."""
    import inspect
    if p is None:
        return None
    ann = p.annotation
    if isinstance(ann, str):
        ann = {"int": int, "float": float, "bool": bool, "str": str}.get(ann, inspect.Parameter.empty)
    if ann in (int, float, bool, str):
        return ann
    if ann is inspect.Parameter.empty and type(p.default) in (int, float, bool, str):
        return type(p.default)
    return None


def _coerce(key: str, value: Any, kind: type) -> Any:
    """``value`` as ``kind`` (config files and CAN_* variables give strings), or :class:`BusError`."""
    if kind is bool:
        if isinstance(value, bool) or value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.lower() in ("true", "false", "0", "1"):
            return value.lower() in ("true", "1")
        raise BusError(f"bus keyword {key}: expected true or false, got {value!r}")
    if kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
            return int(value)
        lo_hi = BUS_KWARG_RANGES.get(key)
        span = f" {lo_hi[0]}..{lo_hi[1]}" if lo_hi else ""
        raise BusError(f"bus keyword {key}: expected an integer{span}, got {value!r}")
    if kind is float:
        try:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        except (TypeError, ValueError):
            raise BusError(f"bus keyword {key}: expected a number, got {value!r}") from None
    if kind is str and not isinstance(value, str):
        raise BusError(f"bus keyword {key}: expected a string, got {value!r}")
    return value


def check_bus_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check what a bus would be opened with, without opening it; returns the effective configuration.

    The interface must be python-can's and importable; every key must be one that interface accepts
    (:func:`accepted_bus_keys`: its ``__init__`` parameters, the keys its ``**kwargs`` reads, python-can's
    common keys); values of the types its signature states, in :data:`BUS_KWARG_RANGES`; the channel
    present (a SocketCAN network interface in ``/sys/class/net``, a multicast group for udp_multicast).
    """
    eff = effective_bus_config(cfg)
    interface = eff.get("interface")
    if interface is None:
        raise BusError("no bus interface configured (give -i/--interface)")
    known = accepted_bus_keys(interface)
    unknown = [k for k in eff if k not in known]
    if unknown and _kwargs_read_in(bus_class(interface))[1]:
        where = "" if unknown[0] in cfg else " (from python-can's configuration: CAN_* environment or config file)"
        raise BusError(f"bus keyword {unknown[0]!r}{where} is not accepted by interface {interface} "
                       f"(known: {', '.join(sorted(k for k in known if k != 'interface'))})")
    for key, value in list(eff.items()):
        kind = _expected_type(known[key])
        if key in BUS_KWARG_RANGES:
            kind = int
        elif key == "spin_us":
            kind = float
        elif key == "accelerate":
            kind = bool
        if kind is None or value is None or (key == "channel"):
            continue
        eff[key] = value = _coerce(key, value, kind)
        if key in BUS_KWARG_RANGES:
            lo, hi = BUS_KWARG_RANGES[key]
            if not lo <= value <= hi:
                raise BusError(f"bus keyword {key}: must be within {lo}..{hi}, got {value}")
        if key == "spin_us" and not (0.0 <= value <= SPIN_US_MAX):
            raise BusError(f"bus keyword spin_us: must be within 0..{SPIN_US_MAX:g} us, got {value!r}")
    _check_channel(interface, eff.get("channel"))
    return eff


def _check_channel(interface: str, channel: Any) -> None:
    if interface == "socketcan" and sys.platform.startswith("linux"):
        if not channel:
            raise BusError("interface socketcan needs -c/--channel (a CAN network interface, e.g. vcan0)")
        if not os.path.exists(f"/sys/class/net/{channel}"):
            present = sorted(n for n in os.listdir("/sys/class/net")
                             if os.path.exists(f"/sys/class/net/{n}/type")
                             and open(f"/sys/class/net/{n}/type").read().strip() == "280")  # ARPHRD_CAN
            raise BusError(f"-c/--channel {channel}: no such CAN network interface on this host "
                           f"(/sys/class/net/{channel}; CAN interfaces here: {', '.join(present) or 'none'})")
    elif interface == EMBEDDED_INTERFACE and channel is not None:
        import ipaddress
        try:
            ok = ipaddress.ip_address(str(channel)).is_multicast
        except ValueError:
            ok = False
        if not ok:
            raise BusError(f"-c/--channel {channel}: udp_multicast needs an IPv4 or IPv6 multicast group "
                           f"address, e.g. {EMBEDDED_CHANNEL}")
