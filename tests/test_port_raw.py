"""hrg_wire.port on a bus with a raw API (localbus's send_frame / recv_frame): no can.Message for a contract frame it
returns, and everything else as on the Message path -- the same frames returned, the same rejections counted and
sampled, the same log, byte for byte; a bus without the raw API keeps the Message path."""

from __future__ import annotations

import os

import can
import numpy as np

from hrg_wire.contract import E2E_SIGNALS, Contract
from hrg_wire.port import RX_KINDS, Frame, Port, has_raw_api

from frames_support import spoil_crc

CONTRACT = Contract.load()
PICKOFF, FORCER, STATUS, TELEMETRY = CONTRACT.pickoff, CONTRACT.forcer, CONTRACT.status, CONTRACT.telemetry


class MessageOnly:
    """A localbus seen through python-can's API only (send, recv): a bus without the raw API."""

    def __init__(self, bus: can.BusABC):
        self.send, self.recv = bus.send, bus.recv


class Recorder(can.Listener):
    """Every message the port logs, as all its fields."""

    def __init__(self):
        self.fields: list[tuple] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.fields.append((msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                            msg.is_error_frame, msg.channel, msg.dlc, bytes(msg.data), msg.is_fd, msg.is_rx,
                            msg.bitrate_switch, msg.error_state_indicator))


def adversarial(rng: np.random.Generator, n: int) -> list[can.Message]:
    """``n`` frames of every kind the port tells apart: usable ones (genuine and with a wrong CRC, with and without
    BRS), on its own ids (foreign), unknown 11- and 29-bit ids, a contract id in 29 bits, classic on a contract id,
    every wrong length, error and remote frames."""
    fd = dict(is_fd=True, bitrate_switch=True, is_extended_id=False)
    out = []
    for i in range(n):
        codec = (PICKOFF, FORCER, STATUS, TELEMETRY)[i % 4]
        kind = int(rng.integers(9))
        length = codec.message.length
        if kind == 0:
            out.append(can.Message(arbitration_id=int(rng.integers(0x800)), is_error_frame=True, dlc=8,
                                   data=rng.bytes(8)))
        elif kind == 1:
            out.append(can.Message(arbitration_id=codec.frame_id, is_extended_id=bool(i % 2), is_remote_frame=True,
                                   dlc=int(rng.integers(9))))
        elif kind == 2:
            out.append(can.Message(arbitration_id=int(rng.integers(1 << 29)), data=rng.bytes(12),
                                   **{**fd, "is_extended_id": True}))
        elif kind == 3:
            out.append(can.Message(arbitration_id=codec.frame_id, data=rng.bytes(length),
                                   **{**fd, "is_extended_id": True}))
        elif kind == 4:
            out.append(can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=rng.bytes(8)))
        elif kind == 5:
            wrong = [m for m in (0, 8, 12, 16, 20, 24, 32, 48, 64) if m != length]
            out.append(can.Message(arbitration_id=codec.frame_id, data=rng.bytes(int(rng.choice(wrong))), **fd))
        elif kind == 6:
            out.append(can.Message(arbitration_id=codec.frame_id, data=spoil_crc(codec, bytearray(rng.bytes(length))),
                                   **fd))
        elif kind == 7:  # genuine, BRS or not, ESI or not
            out.append(can.Message(arbitration_id=codec.frame_id, data=rng.bytes(length), is_fd=True,
                                   bitrate_switch=bool(i % 3), error_state_indicator=not i % 5))
        else:
            out.append(codec.encode(_values(codec, rng)))
    return out


def _values(codec, rng):
    return {s.name: 0.0 if s.name.startswith("Counter") or s.name in ("Mode", "Cycle") else float(rng.normal())
            for s in codec.message.signals if s.name not in E2E_SIGNALS}


def _returned(port: Port) -> list[tuple]:
    out = []
    while (got := port.recv(0.0)) is not None:
        codec, msg = got
        out.append((codec.name, msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                    bytes(msg.data), msg.timestamp))
    return out


def test_a_port_on_localbus_takes_frames_raw_and_judges_everything_as_the_message_path(tmp_path):
    """One sender, two ports of the emulator's side on one localbus channel: one on the raw API, one on
    python-can's send/recv.  1500 adversarial frames: the same frames returned (the raw one's Frames, no
    Messages), the same counts of every kind, the same samples, the same log (every field, and the log files byte
    for byte); sending the same frames both ways."""
    channel = f"port-raw-{os.getpid()}"
    sender = can.Bus(interface="localbus", channel=channel)
    buses = [can.Bus(interface="localbus", channel=channel), can.Bus(interface="localbus", channel=channel)]
    recorders, ports = [Recorder(), Recorder()], []
    files = [can.Logger(str(tmp_path / f"{name}.log")) for name in ("raw", "plain")]
    try:
        for bus, rec, file, name in zip(buses, recorders, files, ("raw", "plain")):
            ports.append(Port(bus if name == "raw" else MessageOnly(bus), CONTRACT, (PICKOFF, STATUS),
                              (FORCER, TELEMETRY), _Both(rec, file)))
        raw, plain = ports
        assert raw.raw and not plain.raw
        frames = adversarial(np.random.default_rng(11), 1500)
        got = [[], []]
        for i in range(0, len(frames), 8):  # in bursts the queues hold
            for m in frames[i:i + 8]:
                sender.send(m)
            for port, out in zip(ports, got):
                out += _returned(port)
        own = PICKOFF.encode(_values(PICKOFF, np.random.default_rng(1)))
        for port in ports:
            port.send(own)
        for port in ports:
            port.flush_log()
        for f in files:
            f.stop()
    finally:
        for bus in (sender, *buses):
            bus.shutdown()
    assert got[0] == got[1] and len(got[0]) > 100, (raw.counts(), plain.counts())
    assert raw.counts() == plain.counts()
    assert all(raw.rx[k] > 10 for k in RX_KINDS if k != "undecodable")
    assert raw.counts()["received"] == len(frames)
    drop = lambda samples: [{k: v for k, v in s.items() if k != "wall_time"} for s in samples]  # noqa: E731
    assert drop(raw.rx_samples) == drop(plain.rx_samples) and len(raw.rx_samples) == 20
    rx = [[f for f in rec.fields if f[9]] for rec in recorders]
    assert rx[0] == rx[1] and len(rx[0]) == len(frames)
    tx = [[f[1:] for f in rec.fields if not f[9]] for rec in recorders]
    assert tx[0] == tx[1] and len(tx[0]) == 1
    text = [(tmp_path / f"{name}.log").read_bytes().splitlines() for name in ("raw", "plain")]
    assert text[0][:-1] == text[1][:-1] and len(text[0]) == len(frames) + 1  # the last: the frame each sent


class _Both(can.Listener):
    def __init__(self, *listeners):
        self.listeners = listeners

    def on_message_received(self, msg: can.Message) -> None:
        for listener in self.listeners:
            listener.on_message_received(msg)


def test_a_contract_frame_comes_back_as_a_frame_of_its_fields():
    channel = f"port-raw-frame-{os.getpid()}"
    a, b = can.Bus(interface="localbus", channel=channel), can.Bus(interface="localbus", channel=channel)
    try:
        port = Port(a, CONTRACT, (PICKOFF,), (FORCER,))
        msg = FORCER.encode(_values(FORCER, np.random.default_rng(2)))
        b.send(msg)
        codec, frame = port.recv(1.0)
    finally:
        a.shutdown()
        b.shutdown()
    assert codec is FORCER and type(frame) is Frame
    assert (frame.arbitration_id, frame.is_extended_id, frame.is_fd, frame.bitrate_switch, frame.data, frame.is_rx) \
        == (FORCER.frame_id, False, True, True, bytes(msg.data), True) and type(frame.data) is bytes
    assert 0 < frame.timestamp


def test_a_frame_sent_raw_is_the_message_paths_frame_on_the_bus_and_in_the_log():
    """A Frame sent by a port on the raw API and by one without it: the same frame on the bus (but its stamp), the
    same log entry (but its stamp), each stamped by the port."""
    channel = f"port-raw-send-{os.getpid()}"
    buses = [can.Bus(interface="localbus", channel=channel) for _ in range(3)]
    recorders = [Recorder(), Recorder()]
    try:
        ports = [Port(buses[0], CONTRACT, (PICKOFF,), (FORCER,), recorders[0]),
                 Port(MessageOnly(buses[1]), CONTRACT, (PICKOFF,), (FORCER,), recorders[1])]
        data = PICKOFF.encode(_values(PICKOFF, np.random.default_rng(3))).data
        got = []
        for port in ports:
            frame = Frame(PICKOFF.frame_id, False, True, True, bytes(data), 0.0, False)
            port.send(frame)
            port.flush_log()
            msg = buses[2].recv(1.0)
            assert frame.timestamp > 0 and frame.is_rx is False
            got.append((msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                        msg.error_state_indicator, msg.dlc, bytes(msg.data)))
    finally:
        for bus in buses:
            bus.shutdown()
    assert got[0] == got[1] == (PICKOFF.frame_id, False, True, True, False, len(data), bytes(data))
    assert recorders[0].fields[0][1:] == recorders[1].fields[0][1:]
    assert [p.counts()["sent"] for p in ports] == [1, 1]


def test_only_a_bus_with_the_whole_raw_api_is_raw():
    channel = f"port-raw-api-{os.getpid()}"
    local = can.Bus(interface="localbus", channel=channel)
    virtual = can.Bus(interface="virtual", channel=channel)
    try:
        assert has_raw_api(local) and not has_raw_api(virtual) and not has_raw_api(MessageOnly(local))
        assert Port(local, CONTRACT, (PICKOFF,), (FORCER,)).raw
        assert not Port(virtual, CONTRACT, (PICKOFF,), (FORCER,)).raw
    finally:
        local.shutdown()
        virtual.shutdown()
