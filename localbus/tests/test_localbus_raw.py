"""localbus's raw API (``send_frame``, ``recv_frame``, ``frame_message``, ``frame_flags``): frames as their fields,
no ``can.Message``; the same frames, the same semantics and the same counts as ``send`` / ``recv``."""

from __future__ import annotations

import socket
import time

import can
import pytest

from can_localbus import FLAGS, members, wire

from localbus_fixtures import localbuses  # noqa: F401 (fixture)

F = FLAGS

# every kind of frame a bus carries: (arbitration_id, flags, dlc, data)
FRAMES = [
    (0x123, F.fd | F.brs, 24, bytes(range(24))),
    (0x1ABCDEF, F.extended | F.fd, 64, bytes(range(64))),
    (0x7FF, F.fd | F.brs | F.esi, 0, b""),
    (0x10, 0, 8, b"\x01\x02\x03\x04\x05\x06\x07\x08"),
    (0x10, F.extended, 3, b"abc"),
    (0x55, F.remote, 6, b""),
    (0x1234567, F.extended | F.remote, 0, b""),
    (0x004, F.error, 8, bytes((0, 1, 0, 0, 0, 0, 0, 0))),
]


def fields(msg: can.Message) -> tuple:
    """Everything a Message says (python-can's ``Message.equals`` leaves ``is_rx`` and ``channel`` out)."""
    return (msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.channel,
            msg.dlc, bytes(msg.data), msg.is_fd, msg.is_rx, msg.bitrate_switch, msg.error_state_indicator)


def message_of(arbitration_id: int, flags: int, dlc: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=bool(flags & F.extended),
                       is_remote_frame=bool(flags & F.remote), is_error_frame=bool(flags & F.error),
                       is_fd=bool(flags & F.fd), bitrate_switch=bool(flags & F.brs),
                       error_state_indicator=bool(flags & F.esi), dlc=dlc, data=data)


@pytest.mark.parametrize("wire_time", [False, True])
def test_recv_frame_gives_the_frames_recv_gives(localbuses, wire_time):
    """Frames sent with send and with send_frame, received by one member with recv_frame and by another with
    recv: frame_message of each raw frame is the message recv gave, field for field (time stamp included), in
    the same order; a frame sent both ways is the same frame but for its stamp; with wire time too."""
    timing = dict(bitrate=1_000_000, data_bitrate=5_000_000) if wire_time else {}
    tx, raw, plain = localbuses(**timing), localbuses(**timing), localbuses(**timing)
    for arbitration_id, flags, dlc, data in FRAMES:
        tx.send(message_of(arbitration_id, flags, dlc, data))
        tx.send_frame(arbitration_id, data, flags, dlc=dlc if flags & F.remote else None)
    raws = [raw.recv_frame(1.0) for _ in range(2 * len(FRAMES))]
    msgs = [plain.recv(1.0) for _ in range(2 * len(FRAMES))]
    assert raw.recv_frame(0.0) is None and plain.recv(0.0) is None
    assert all(isinstance(f[3], bytes) and isinstance(f[4], float) for f in raws)
    assert sorted(f[:4] for f in raws) == sorted(2 * FRAMES)
    got, want = [fields(raw.frame_message(f)) for f in raws], [fields(m) for m in msgs]
    if wire_time:  # error frames are delivered at once, the others when they have ended on the bus
        assert sorted(got) == sorted(want)
        assert raw.stats["wire"]["frames"] == plain.stats["wire"]["frames"] == 2 * len(FRAMES) - 2
    else:
        assert got == want
        assert all(a[1:] == b[1:] for a, b in zip(want[::2], want[1::2]))  # sent both ways: the same but the stamp


def test_own_copies_carry_the_own_flag(localbuses):
    bus = localbuses(receive_own_messages=True)
    bus.send_frame(0x42, b"\x01\x02", F.fd)
    frame = bus.recv_frame(1.0)
    assert frame[:4] == (0x42, F.fd | F.own, 2, b"\x01\x02")
    assert bus.frame_message(frame).is_rx is False


def test_recv_frame_applies_the_filters(localbuses):
    tx = localbuses()
    rx = localbuses(can_filters=[{"can_id": 0x42, "can_mask": 0x7FF, "extended": False}])
    tx.send_frame(0x43, b"x", 0)
    tx.send_frame(0x42, b"y", 0)
    assert rx.recv_frame(1.0)[:4] == (0x42, 0, 1, b"y")
    assert rx.recv_frame(0.01) is None


def test_a_classic_bus_neither_sends_nor_receives_fd_frames(localbuses):
    fd, classic = localbuses(), localbuses(fd=False)
    with pytest.raises(can.CanOperationError, match="fd=False"):
        classic.send_frame(0x10, b"x", F.fd)
    fd.send_frame(0x10, b"x", F.fd)
    fd.send_frame(0x11, b"y", 0)
    assert classic.recv_frame(1.0)[:4] == (0x11, 0, 1, b"y")


@pytest.mark.parametrize("arbitration_id, data, flags, problem", [
    (0x10, b"x", F.own, "flags"),
    (0x10, b"x", 0x40, "flags"),
    (0x10, b"x", 256, "flags"),
    (0x10, b"x", True, "flags"),
    (0x10, b"x", 1.0, "flags"),
    (0x800, b"x", 0, "11-bit"),
    (0x10, bytes(9), 0, "at most 8"),
    (0x10, bytes(65), F.fd, "at most 64"),
    (0x10, b"x", F.remote | F.fd, "flags"),
    (0x10, b"x", F.brs, "flags"),
    (-1, b"x", 0, "arbitration id"),
])
def test_send_frame_refuses_what_no_bus_carries(localbuses, arbitration_id, data, flags, problem):
    """As send refuses a Message no CAN bus can carry: can.CanOperationError naming the problem, nothing sent."""
    tx, rx = localbuses(), localbuses()
    with pytest.raises(can.CanOperationError, match=problem):
        tx.send_frame(arbitration_id, data, flags)
    assert rx.recv_frame(0.01) is None


def test_a_bad_datagram_is_counted_alike_on_both_paths(localbuses):
    """A datagram that is no frame is dropped and counted in stats (invalid_datagrams) by recv_frame as by recv."""
    tx, raw, plain = localbuses(), localbuses(), localbuses()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as intruder:
        for rx in (raw, plain):
            intruder.sendto(b"Lnonsense", members.data_address(rx.channel, rx.member))
    tx.send_frame(0x10, b"ok", 0)
    assert raw.recv_frame(1.0)[3] == b"ok" and bytes(plain.recv(1.0).data) == b"ok"
    assert raw.stats == plain.stats and raw.stats["invalid_datagrams"] == 1


def test_recv_frame_times_out(localbuses):
    rx = localbuses()
    t0 = time.monotonic()
    assert rx.recv_frame(0.05) is None
    assert time.monotonic() - t0 >= 0.05


def test_frame_flags_are_the_datagrams():
    assert F == (wire.EXTENDED, wire.REMOTE, wire.ERROR, wire.FD, wire.BRS, wire.ESI, wire.OWN)
    datagram = wire.pack(message_of(0x1ABCDEF, F.extended | F.fd | F.brs, 3, b"abc"), 1.5)
    assert datagram[wire.FLAGS_OFFSET] == F.extended | F.fd | F.brs
    assert wire.unpack_frame(datagram) == (0x1ABCDEF, F.extended | F.fd | F.brs, 3, b"abc", 1.5)
