"""What only localbus does (python-can's ``virtual`` has no counterpart): kernel filters, ``fileno``,
``BusState``, ``fd=False``, held frames, overruns, evictions, membership, refusals, claims."""

from __future__ import annotations

import logging
import math
import selectors
import socket
import struct
import threading
import time

import can
import pytest

from can_localbus import bus as bus_module
from can_localbus import members, wire

from localbus_fixtures import localbuses  # noqa: F401 (fixture)


def msg(arb_id: int = 0x10, data: bytes = b"\x00", **kw) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=data, **kw)


def queue_depth() -> int:
    """Datagrams the kernel queues for a socket that does not read: net.unix.max_dgram_qlen + 1."""
    with open("/proc/sys/net/unix/max_dgram_qlen") as f:
        return int(f.read()) + 1


def test_filters_run_in_the_kernel(localbuses):
    """Frames the filter refuses never take a queue slot: far more of them than the queue holds pass
    without any wait (send_timeout=0 would count an overrun at once), then the one wanted arrives."""
    tx = localbuses(send_timeout=0)
    rx = localbuses(can_filters=[{"can_id": 0x42, "can_mask": 0x7FF, "extended": False}])
    assert rx.kernel_filtered
    for _ in range(10 * queue_depth()):
        tx.send(msg(0x43))
    tx.send(msg(0x42))
    assert tx.undelivered == 0
    assert rx.recv(1.0).arbitration_id == 0x42 and rx.recv(0.01) is None


def test_fileno_works_with_selectors(localbuses):
    tx, rx = localbuses(), localbuses()
    with selectors.DefaultSelector() as sel:
        sel.register(rx.fileno(), selectors.EVENT_READ)
        assert sel.select(0) == []
        tx.send(msg())
        assert len(sel.select(1.0)) == 1
        assert rx.recv(0) is not None


def test_bus_state(localbuses):
    tx, rx = localbuses(), localbuses(state=can.BusState.PASSIVE)
    assert tx.state is can.BusState.ACTIVE and rx.state is can.BusState.PASSIVE
    with pytest.raises(can.CanOperationError, match="PASSIVE"):
        rx.send(msg())
    tx.send(msg())
    assert rx.recv(1.0) is not None  # listen only
    rx.state = can.BusState.ACTIVE
    rx.send(msg(0x11))
    assert tx.recv(1.0).arbitration_id == 0x11
    with pytest.raises(ValueError):
        rx.state = can.BusState.ERROR


def test_fd_false_is_classic_can(localbuses):
    classic, fd = localbuses(fd=False), localbuses()
    assert classic.protocol is can.CanProtocol.CAN_20 and fd.protocol is can.CanProtocol.CAN_FD
    with pytest.raises(can.CanOperationError, match="FD"):
        classic.send(msg(is_fd=True))
    fd.send(msg(0x1, is_fd=True))
    fd.send(msg(0x2))
    assert classic.recv(1.0).arbitration_id == 0x2  # the FD frame is not received by a classic member


@pytest.mark.parametrize("bad", [msg(0x800), can.Message(arbitration_id=0x20000000, is_extended_id=True),
                                 msg(data=bytes(9)), msg(data=bytes(65), is_fd=True), msg(data=b"12", dlc=5),
                                 msg(data=b"", is_remote_frame=True, is_fd=True), msg(bitrate_switch=True),
                                 msg(data=b"", is_remote_frame=True, is_error_frame=True)],
                         ids=["standard-id-12-bits", "extended-id-30-bits", "classic-9-bytes", "fd-65-bytes",
                              "dlc-not-length", "remote-fd", "brs-classic", "remote-error"])
def test_frames_no_can_bus_carries_are_refused(localbuses, bad):
    """What a receiver would drop (python-can's Message(check=True) rules) is refused at send."""
    with pytest.raises(can.CanOperationError, match="localbus"):
        localbuses().send(bad)


@pytest.mark.parametrize("channel", ["", "a b", "x/y", "@x", ".hidden", "a" * 65, None, 1.5])
def test_bad_channel_names_are_refused(channel):
    with pytest.raises(ValueError, match="channel"):
        can.Bus(interface="localbus", channel=channel) if channel is not None else members.check_channel(None)


@pytest.mark.parametrize("key, value", [("send_timeout", -1), ("send_timeout", "soon"), ("poll_us", -1),
                                        ("poll_us", 2e6), ("poll_us", float("inf")), ("poll_us", True)])
def test_bad_numbers_are_refused(key, value):
    with pytest.raises(ValueError, match=key):
        can.Bus(interface="localbus", channel="ok", **{key: value})


def test_polling_pauses_while_the_thread_waits_for_a_cpu():
    """can_localbus.polling: above HIGH of the wall time spent runnable but not running it stops polling,
    below LOW it polls again (the run-queue wait read from schedstat, here given)."""
    from can_localbus import polling
    p = polling.Polling(300)
    assert p.now_s() == 300e-6
    waited = [0.0]
    p._waited_s = lambda: waited[0]
    t = polling.time.perf_counter()
    p._last, waited[0] = (t - 0.1, 0.0), 0.05     # waited half the time: contended
    p._check()
    assert p.poll_s == 0.0 and p.paused == 1
    p._last, waited[0] = (polling.time.perf_counter() - 0.1, 0.05), 0.051  # 1 %: a CPU of its own again
    p._check()
    assert p.poll_s == 300e-6
    p.close()


def test_a_member_that_reads_late_gets_every_frame_in_order(localbuses):
    """No back-pressure: a sender faster than a reader holds the frames the reader's queue has no room for
    and hands them over, in order, at its next sends and at shutdown: nothing lost, nothing undelivered."""
    tx, rx = localbuses(), localbuses()
    count, got = 2000, []
    reader = threading.Thread(target=lambda: got.extend(rx.recv(5.0) for _ in range(count)))
    for k in range(count):
        tx.send(msg(data=k.to_bytes(2, "big")))
        if k == queue_depth():
            assert tx.stats["held"] == 1  # the reader is not started yet: its queue is full, the frame held
            reader.start()
    tx.shutdown()  # hands over what is still held
    reader.join()
    assert [int.from_bytes(m.data, "big") for m in got] == list(range(count))
    assert tx.undelivered == 0


def test_a_member_that_does_not_read_is_overrun_counted_and_told(localbuses, caplog):
    """Frames held for a member past send_timeout are counted as undelivered (the other members have them),
    later frames to it too, without any send waiting; when it reads again it first gets SocketCAN's
    receive-overflow error frame."""
    tx, reader, sleeper = localbuses(send_timeout=0.05), localbuses(), localbuses()
    depth, extra = queue_depth(), 5
    with caplog.at_level(logging.WARNING, logger="can.localbus"):
        for k in range(depth + extra):
            tx.send(msg(data=bytes((k,))))
            assert reader.recv(1.0).data[0] == k  # the member that reads misses nothing
        assert tx.stats["held"] == extra and tx.undelivered == 0
        time.sleep(0.1)  # past send_timeout for the held frames
        tx.send(msg(data=bytes((depth + extra,))))
        assert reader.recv(1.0).data[0] == depth + extra
    assert tx.undelivered == tx.undelivered_to[sleeper.member] == extra + 1
    assert tx.stats["held"] == 0
    assert "has not read for 0.05 s" in caplog.text
    got = [sleeper.recv(1.0) for _ in range(depth)]
    assert [m.data[0] for m in got] == list(range(depth))
    tx.send(msg(data=b"\xff"))
    overflow = sleeper.recv(1.0)
    assert overflow.is_error_frame and overflow.arbitration_id == wire.CAN_ERR_CRTL
    assert overflow.data[1] == wire.CAN_ERR_CRTL_RX_OVERFLOW
    assert sleeper.recv(1.0).data == b"\xff"
    assert f"{extra + 1} frames were not delivered" in caplog.text


def test_a_member_that_stays_behind_is_evicted(localbuses, monkeypatch):
    """Overrun and still without room EVICT_AFTER_S later, a member is sent nothing more; the others go on.
    One that has room again in time is not evicted (a real-time sender, send_timeout=0, overruns a member at
    its first full queue: a short pause of the reader must not end its run)."""
    monkeypatch.setattr(bus_module, "EVICT_AFTER_S", 0.05)
    tx, reader, hung, pausing = localbuses(send_timeout=0), localbuses(), localbuses(), localbuses()
    for k in range(3 * queue_depth()):
        tx.send(msg(data=bytes((k,))))
        assert reader.recv(1.0).data[0] == k
        if (k + 1) % (queue_depth() + 2) == 0:
            while pausing.recv(0) is not None:  # reads now and then, just too late
                pass
    assert tx.evicted == [] and hung.member in tx.undelivered_to and pausing.member in tx.undelivered_to
    time.sleep(0.1)
    while pausing.recv(0) is not None:
        pass
    tx.send(msg(0x33))
    assert tx.evicted == [hung.member] and sorted(tx.peers) == sorted([reader.member, pausing.member])
    assert reader.recv(1.0).arbitration_id == 0x33
    got = pausing.recv(1.0)
    assert (pausing.recv(1.0) if got.is_error_frame else got).arbitration_id == 0x33
    while hung.recv(0) is not None:
        pass
    tx.send(msg(0x34))
    assert reader.recv(1.0).arbitration_id == 0x34 and hung.recv(0.05) is None


def test_peers_follow_joins_and_clean_leaves(localbuses):
    a, b = localbuses(), localbuses()
    assert a.peers == [] and b.peers == [a.member]  # a learns of b at its next send
    a.send(msg())
    assert a.peers == [b.member]
    c = localbuses()
    b.shutdown()
    a.send(msg())
    assert sorted(a.peers) == sorted([c.member])


def datagram(flags: int = 0, dlc: int = 1, reserved: int = 0, arb_id: int = 0x10, stamp: float = 1.0,
             data: bytes = b"\x00") -> bytes:
    return struct.pack("!BBBBId", wire.FORMAT, flags, dlc, reserved, arb_id, stamp) + data


@pytest.mark.parametrize("bad", [b"not a frame", datagram(stamp=math.nan), datagram(stamp=math.inf),
                                 datagram(stamp=-1.0), datagram(stamp=2.0 ** 40), datagram(reserved=1),
                                 datagram(flags=0x40), datagram(flags=wire.REMOTE | wire.FD, dlc=0, data=b""),
                                 datagram(flags=wire.BRS), datagram(dlc=2), datagram(dlc=9, data=bytes(9)),
                                 datagram(arb_id=0x800), datagram(flags=wire.EXTENDED, arb_id=0x20000000),
                                 datagram(data=bytes(65), dlc=65, flags=wire.FD)],
                         ids=["garbage", "nan", "inf", "negative", "2**40", "reserved", "flag6", "remote-fd", "brs",
                              "dlc", "classic9", "id11", "id29", "fd65"])
def test_a_datagram_that_is_no_valid_frame_is_dropped_and_counted(localbuses, bad):
    """Every field is checked before python-can (or a log writer) sees the frame: a NaN time stamp never
    reaches can.BLFWriter.  The datagram is dropped and counted; the same receive goes on to the next frame."""
    tx, rx = localbuses(), localbuses()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.sendto(bad, members.data_address(localbuses.channel, rx.member))
    tx.send(msg(0x7))
    got = rx.recv(1.0)
    assert got.arbitration_id == 0x7 and rx.invalid == rx.stats["invalid_datagrams"] == 1
    assert rx.recv(0) is None


def test_a_remote_frame_datagram_is_valid():
    d = datagram(flags=wire.REMOTE, dlc=8, data=b"")
    m = wire.unpack(d, "c")
    assert m.is_remote_frame and m.dlc == 8 and m.data == b""
    with pytest.raises(ValueError, match="time stamp nan"):
        wire.unpack(datagram(stamp=math.nan), "c")


@pytest.mark.parametrize("name", [b"\xff", b"x", "12.zzzzzzzz".encode(), b"12.abcdef01/sub"])
def test_a_socket_under_the_channel_that_is_no_member_name_is_refused(localbuses, name):
    """A socket bound as can_localbus/CHANNEL/\\xff and a hint: no crash (UnicodeEncodeError), no frames to it,
    counted in stats."""
    tx, rx = localbuses(), localbuses()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as odd:
        odd.bind(b"\0can_localbus/" + localbuses.channel.encode() + b"/" + name)
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as hint:
            hint.sendto(wire.membership(wire.HELLO, "x"), members.control_address(localbuses.channel, tx.member))
        tx.send(msg(0x8))
        assert rx.recv(1.0).arbitration_id == 0x8
        assert tx.peers == [rx.member]
        assert tx.stats["refused_members"] == (0 if b"/" in name else 1)
        odd.setblocking(False)
        with pytest.raises(BlockingIOError):
            odd.recv(100)


def test_a_claimed_channel_refuses_a_second_claim(localbuses):
    first = localbuses(claim=True)
    with pytest.raises(can.CanInitializationError, match=f"localbus channel {localbuses.channel} is in use"):
        localbuses(claim=True)
    assert localbuses().peers == [first.member]  # joining without a claim is not refused
    first.shutdown()
    localbuses(claim=True).shutdown()  # released with its bus


def test_wire_format_is_the_documented_struct():
    m = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True, bitrate_switch=True,
                    data=b"\x01\x02\x03")
    d = wire.pack(m, 1.5)
    assert d == bytes((0x4C, 0x01 | 0x08 | 0x10, 3, 0)) + (0x1ABCDE).to_bytes(4, "big") + \
        bytes.fromhex("3ff8000000000000") + b"\x01\x02\x03"
    back = wire.unpack(d, "c")
    assert back.timestamp == 1.5 and back.arbitration_id == 0x1ABCDE and bytes(back.data) == b"\x01\x02\x03"


def test_a_send_only_bus_is_no_member_and_never_fills(localbuses):
    """receive=False (python -m can.player -i localbus --bus-kwargs receive=False): the others do not send
    to it, so it never needs to read; it still learns of members that join after it."""
    player = localbuses(receive=False, send_timeout=0)
    rx = localbuses()
    assert [m for m, _ in members.members(localbuses.channel)] == [rx.member]
    for k in range(5 * queue_depth()):
        rx.send(msg(data=bytes((k % 256,))))  # nobody to wait for
        player.send(msg(0x20, data=bytes((k % 256,))))
        assert rx.recv(1.0).arbitration_id == 0x20
    assert rx.undelivered == player.undelivered == 0
    assert player.recv(0.01) is None
    late = localbuses()
    player.send(msg(0x21))
    assert late.recv(1.0).arbitration_id == 0x21
    with pytest.raises(ValueError, match="receive_own_messages"):
        can.Bus(interface="localbus", channel=localbuses.channel, receive=False, receive_own_messages=True)
