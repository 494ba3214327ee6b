"""Bare transport round trip for scripts/bench: a CAN FD ping-pong between two processes.

    python scripts/bench_transport.py ping --bus fast|stock --port P [--count N] [--interface ...]

The ping side starts the pong side as a child process on the same bus, then sends an ``ping_bytes``-byte
frame (id 0x100, as HRG_PICKOFF) and waits for the ``pong_bytes``-byte answer (id 0x110, as HRG_FORCER),
``count`` times; it prints one JSON line with the round-trip statistics.  Nothing but python-can: no
codec, no plant, no controller -- the floor a lock-step cycle is compared with.

``--bus fast`` opens the bus the way the nodes do (:func:`hrg_wire.bus.open_bus_config`: for
udp_multicast the fast path, see ``hrg_wire.bus.FastUdpMulticastBus``); ``--bus stock`` opens python-can's
own bus (``can.Bus``), frames this side sent itself are skipped by id.  udp_multicast always gets
``hop_limit=0``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import can

PING_ID, PONG_ID, STOP_ID = 0x100, 0x110, 0x1FF
WARMUP = 200


def open_bus(kind: str, interface: str, channel: str, port: int | None):
    cfg = {"interface": interface, "channel": channel, "fd": True}
    if interface == "udp_multicast":
        cfg.update(port=port, hop_limit=0)
    if kind == "fast":
        from hrg_wire.bus import open_bus_config
        return open_bus_config(cfg)
    return can.Bus(**cfg)


def frame(arb_id: int, size: int) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes(size), is_fd=True, bitrate_switch=True,
                       is_extended_id=False)


def pong(args) -> int:
    bus = open_bus(args.bus, args.interface, args.channel, args.port)
    reply = frame(PONG_ID, args.pong_bytes)
    try:
        print("ready", flush=True)
        while True:
            msg = bus.recv(10.0)
            if msg is None or msg.arbitration_id == STOP_ID:
                return 0
            if msg.arbitration_id == PING_ID:
                bus.send(reply)
    finally:
        bus.shutdown()


def ping(args) -> int:
    bus = open_bus(args.bus, args.interface, args.channel, args.port)
    child = subprocess.Popen([sys.executable, __file__, "pong", "--bus", args.bus, "--port", str(args.port),
                              "--interface", args.interface, "--channel", args.channel,
                              "--pong-bytes", str(args.pong_bytes)], stdout=subprocess.PIPE, text=True)
    try:
        child.stdout.readline()  # "ready": its socket is open
        out = frame(PING_ID, args.ping_bytes)
        rtts, lost = [], 0
        for _ in range(args.count + WARMUP):
            t0 = time.perf_counter()
            bus.send(out)
            while True:
                msg = bus.recv(0.05)
                if msg is None:  # a lost datagram (or the child is slow to start): ask again
                    lost += 1
                    bus.send(out)
                    continue
                if msg.arbitration_id == PONG_ID:
                    break
            rtts.append(time.perf_counter() - t0)
        bus.send(frame(STOP_ID, 0))
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
        bus.shutdown()
    rtts = sorted(rtts[WARMUP:])
    us = [r * 1e6 for r in rtts]
    print(json.dumps({"median_us": statistics.median(us), "p10_us": us[len(us) // 10],
                      "p90_us": us[len(us) * 9 // 10], "mean_us": statistics.fmean(us), "count": len(us),
                      "resent": lost, "ping_bytes": args.ping_bytes, "pong_bytes": args.pong_bytes}))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("role", choices=("ping", "pong"))
    p.add_argument("--bus", choices=("fast", "stock"), default="fast")
    p.add_argument("--interface", default="udp_multicast")
    p.add_argument("--channel", default="239.74.163.2")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--count", type=int, default=20000)
    p.add_argument("--ping-bytes", type=int, default=20)
    p.add_argument("--pong-bytes", type=int, default=24)
    args = p.parse_args(argv)
    if args.interface == "udp_multicast" and args.port is None:
        from hrg_wire.bus import free_udp_port
        args.port = free_udp_port()
    return ping(args) if args.role == "ping" else pong(args)


if __name__ == "__main__":
    sys.exit(main())
