"""python-can interface conventions, each test run against ``virtual`` (the reference) and ``localbus``:
what one member sends, the others receive byte for byte, in order, with the sender's time stamp, ``is_rx``,
filters, ``receive_own_messages``, notifiers, shutdown."""

from __future__ import annotations

import threading
import time

import can
import pytest

from localbus_fixtures import buses  # noqa: F401 (fixture)

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def frames() -> list[can.Message]:
    """Every kind of frame a CAN FD bus carries."""
    out = [can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
           can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
           can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xff" * 8),
           can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=5),
           can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_remote_frame=True, dlc=0),
           can.Message(is_error_frame=True, arbitration_id=0, is_extended_id=False, data=b"\x01\x02")]
    for n in FD_LENGTHS:
        for brs, esi in ((True, False), (False, True)):
            out.append(can.Message(arbitration_id=0x100 + n, is_extended_id=n % 2 == 1, is_fd=True,
                                   bitrate_switch=brs, error_state_indicator=esi, data=bytes((i * 7 + n) & 0xFF
                                                                                            for i in range(n))))
    return out


FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
          "bitrate_switch", "error_state_indicator")


def same_frame(a: can.Message, b: can.Message) -> bool:
    return all(getattr(a, f) == getattr(b, f) for f in FIELDS) and bytes(a.data) == bytes(b.data)


class Reader:
    """A member read by a notifier thread (as python-can tools read: can.logger, can.viewer)."""

    def __init__(self, bus: can.BusABC):
        self.buffer = can.BufferedReader()
        self.notifier = can.Notifier(bus, [self.buffer], timeout=0.05)

    def take(self, n: int, timeout: float = 10.0) -> list[can.Message | None]:
        try:
            return [self.buffer.get_message(timeout) for _ in range(n)]
        finally:
            self.notifier.stop()


def test_every_kind_of_frame_arrives_byte_for_byte_in_order(buses):
    tx, rx = buses(), buses()
    reader = Reader(rx)
    sent = frames()
    before = time.time()
    for m in sent:
        tx.send(m)
    got = reader.take(len(sent))
    after = time.time()
    assert all(g is not None for g in got)
    for s, g in zip(sent, got):
        assert same_frame(s, g), (s, g)
        assert g.is_rx
        assert g.channel == buses.channel
        assert before <= g.timestamp <= after  # time.time() of the send: one clock for every member
    assert rx.recv(0.05) is None  # nothing else


def test_interleaved_send_and_receive_in_one_thread(buses):
    tx, rx = buses(), buses()
    for m in frames():
        tx.send(m)
        assert same_frame(m, rx.recv(5.0))


def test_every_member_gets_the_frame_with_the_same_time_stamp(buses):
    tx, members = buses(), [buses() for _ in range(4)]
    tx.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01"))
    got = [m.recv(5.0) for m in members]
    assert all(g is not None and g.arbitration_id == 0x42 for g in got)
    assert len({g.timestamp for g in got}) == 1
    assert tx.recv(0.05) is None  # no own copy unless asked for


def test_receive_own_messages(buses):
    tx, rx = buses(receive_own_messages=True), buses()
    tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"own", is_fd=True))
    own, other = tx.recv(5.0), rx.recv(5.0)
    assert own is not None and other is not None
    assert bytes(own.data) == b"own" and not own.is_rx and other.is_rx
    assert own.timestamp == other.timestamp


def test_many_members_in_one_process_each_hear_all_others_in_order(buses):
    n, count = 6, 200
    ms = [buses() for _ in range(n)]
    readers = [Reader(m) for m in ms]
    for k in range(count):
        for i, m in enumerate(ms):
            m.send(can.Message(arbitration_id=i, is_extended_id=False, data=k.to_bytes(2, "big")))
    for i, r in enumerate(readers):
        seen = {j: [] for j in range(n) if j != i}
        for g in r.take((n - 1) * count):
            assert g is not None
            seen[g.arbitration_id].append(int.from_bytes(g.data, "big"))
        assert all(v == list(range(count)) for v in seen.values()), i
    assert all(m.recv(0.01) is None for m in ms)


@pytest.mark.parametrize("flt, kept", [
    ([{"can_id": 0x100, "can_mask": 0x7F0}], [0x100, 0x105, "x100"]),
    ([{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}], [0x100]),
    ([{"can_id": 0x100, "can_mask": 0x7FF, "extended": True}], ["x100"]),
    ([{"can_id": 0x200, "can_mask": 0x7FF}, {"can_id": 0x105, "can_mask": 0x7FF}], [0x105, 0x200]),
    ([], [0x100, 0x105, 0x200, "x100"]),
], ids=["mask", "standard-only", "extended-only", "two-filters", "none"])
def test_filters(buses, flt, kept):
    tx, rx = buses(), buses(can_filters=flt)
    for aid, ext in ((0x100, False), (0x105, False), (0x200, False), (0x100, True)):
        tx.send(can.Message(arbitration_id=aid, is_extended_id=ext, data=b"\x00"))
    got = []
    while (g := rx.recv(0.1)) is not None:
        got.append(f"x{g.arbitration_id:x}" if g.is_extended_id else g.arbitration_id)
    assert sorted(got, key=str) == sorted(kept, key=str)


def test_filters_changed_while_open(buses):
    tx, rx = buses(), buses()
    rx.set_filters([{"can_id": 0x1, "can_mask": 0x7FF}])
    for aid in (0x1, 0x2):
        tx.send(can.Message(arbitration_id=aid, is_extended_id=False))
    assert rx.recv(1.0).arbitration_id == 0x1 and rx.recv(0.05) is None
    rx.set_filters(None)
    for aid in (0x1, 0x2):
        tx.send(can.Message(arbitration_id=aid, is_extended_id=False))
    assert [rx.recv(1.0).arbitration_id for _ in range(2)] == [0x1, 0x2]


def test_recv_timeout_returns_none(buses):
    rx = buses()
    assert rx.recv(0) is None
    assert rx.recv(0.01) is None


def test_send_from_one_thread_receive_in_another(buses):
    tx, rx = buses(), buses()
    got: list[int] = []
    t = threading.Thread(target=lambda: got.extend(rx.recv(5.0).arbitration_id for _ in range(300)))
    t.start()
    for k in range(300):
        tx.send(can.Message(arbitration_id=k, is_extended_id=False))
    t.join(30)
    assert got == list(range(300))


def test_shutdown(buses):
    tx, rx = buses(), buses()
    rx.shutdown()
    rx.shutdown()  # twice is fine
    tx.send(can.Message(arbitration_id=1, is_extended_id=False))  # the member that left is no obstacle
    with pytest.raises(can.CanOperationError):
        rx.recv(0)
    with pytest.raises(can.CanOperationError):
        rx.send(can.Message(arbitration_id=1, is_extended_id=False))


def test_context_manager_and_iteration(buses):
    with buses() as tx, buses() as rx:
        tx.send(can.Message(arbitration_id=7, is_extended_id=False))
        assert next(iter(rx)).arbitration_id == 7


def test_a_member_that_joins_later_gets_what_is_sent_after_it_joined(buses):
    tx, early = buses(), buses()
    tx.send(can.Message(arbitration_id=1, is_extended_id=False))
    late = buses()
    tx.send(can.Message(arbitration_id=2, is_extended_id=False))
    assert [early.recv(1.0).arbitration_id for _ in range(2)] == [1, 2]
    assert late.recv(1.0).arbitration_id == 2 and late.recv(0.05) is None
