"""A member of a localbus channel in a process of its own, for the tests (``python member.py MODE CHANNEL``).

Modes (frames carry a 4-byte big-endian sequence number; every mode prints ``ready`` once its bus is
open, then one JSON line when it is done):

- ``chorus CHANNEL INDEX N COUNT``: wait for the go frame (id 0x7FF), send COUNT frames on id INDEX, and
  receive until it has COUNT frames from each of the N-1 other chorus members; report what it got.
- ``burst CHANNEL COUNT``: wait for the go frame, send COUNT CAN FD frames on id 0x100 as fast as it can.
- ``listen CHANNEL COUNT``: receive COUNT frames on id 0x100 (ignoring others); report their sequence numbers'
  first value and whether they were consecutive.
- ``idle CHANNEL``: stay on the bus, reading, until killed.
- ``slow CHANNEL``: stay on the bus, reading one frame every 0.9 s, until killed.
- ``hung CHANNEL``: stay on the bus, never reading, until killed.
"""

from __future__ import annotations

import json
import sys
import time

import can

GO_ID, DATA_ID = 0x7FF, 0x100


def seq_frame(arb_id: int, k: int, fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, is_fd=fd, bitrate_switch=fd,
                       data=k.to_bytes(4, "big") + bytes(4))


def wait_go(bus: can.BusABC) -> None:
    while (m := bus.recv(30.0)) is not None and m.arbitration_id != GO_ID:
        pass


def main(argv: list[str]) -> int:
    mode, channel = argv[0], argv[1]
    bus = can.Bus(interface="localbus", channel=channel)
    print("ready", flush=True)
    try:
        if mode == "chorus":
            index, n, count = (int(x) for x in argv[2:5])
            reader = can.BufferedReader()
            notifier = can.Notifier(bus, [reader], timeout=0.05)
            got: dict[int, list[int]] = {j: [] for j in range(n) if j != index}

            def take(m: can.Message) -> None:
                if m.arbitration_id in got:
                    got[m.arbitration_id].append(int.from_bytes(m.data[:4], "big"))

            while (m := reader.get_message(30.0)) is not None and m.arbitration_id != GO_ID:
                take(m)  # the others may start before this member has the go frame
            for k in range(count):
                bus.send(seq_frame(index, k))
            while any(len(v) < count for v in got.values()) and (m := reader.get_message(30.0)) is not None:
                take(m)
            notifier.stop()
            ok = all(v == list(range(count)) for v in got.values())
            print(json.dumps({"index": index, "in_order_complete": ok, "counts": {k: len(v) for k, v in got.items()},
                              "undelivered": bus.undelivered}), flush=True)
        elif mode == "burst":
            count = int(argv[2])
            wait_go(bus)
            for k in range(count):
                bus.send(seq_frame(DATA_ID, k, fd=True))
            print(json.dumps({"sent": count, "undelivered": bus.undelivered}), flush=True)
        elif mode == "listen":
            count = int(argv[2])
            seqs = []
            while len(seqs) < count and (m := bus.recv(30.0)) is not None:
                if m.arbitration_id == DATA_ID:
                    seqs.append(int.from_bytes(m.data[:4], "big"))
            print(json.dumps({"first": seqs[0] if seqs else None, "n": len(seqs),
                              "consecutive": seqs == list(range(seqs[0], seqs[0] + len(seqs))) if seqs else False}),
                  flush=True)
        elif mode == "idle":
            while True:
                bus.recv(1.0)
        elif mode == "slow":
            while True:
                bus.recv(1.0)
                time.sleep(0.9)
        elif mode == "hung":
            while True:
                time.sleep(1.0)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
