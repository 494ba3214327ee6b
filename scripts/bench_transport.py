"""Bare transport round trip for scripts/bench: a CAN FD ping-pong between two processes.

    python scripts/bench_transport.py ping [--interface localbus|udp_multicast|socketcan] [--channel C]
                                          [--port P] [--count N]

The ping side starts the pong side as a child process on the same bus, then sends an ``ping_bytes``-byte
frame (id 0x100, as HRG_PICKOFF) and waits for the ``pong_bytes``-byte answer (id 0x110, as HRG_FORCER),
``count`` times; it prints one JSON line with the round-trip statistics.  Nothing but python-can: no
codec, no plant, no controller -- the floor a lock-step cycle is compared with.

The ping side gives up with a one-line error and exit code 1 when the pong side dies (or never becomes
ready), or when no answer has come for ``--give-up-s`` seconds; a bus that cannot be opened is a one-line
error and exit code 2.  (It used to re-send for ever: for socketcan it started its child with
``--port None``, which the child refused.)

Both sides open the bus the way the nodes do (``can.Bus`` with the nodes' defaults,
:func:`hrg_wire.bus.node_defaults`: localbus ``poll_us``, udp_multicast ``hop_limit=0``); frames a side
sent itself (udp_multicast loops them back) are skipped by id.  localbus gets a channel of its own per run
unless ``--channel`` names one; udp_multicast a free port.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time

import can

PING_ID, PONG_ID, STOP_ID = 0x100, 0x110, 0x1FF
WARMUP = 200
EXIT_FAILED, EXIT_USAGE = 1, 2


class PingError(Exception):
    """The ping-pong could not be done; the message is one line."""


def open_bus(interface: str, channel: str, port: int | None):
    from hrg_wire.bus import BusError, node_defaults, open_bus_config
    cfg = {"interface": interface, "channel": channel, "fd": True}
    if interface == "udp_multicast":
        cfg["port"] = port
    try:
        return open_bus_config(node_defaults(cfg))
    except BusError as exc:
        raise PingError(str(exc)) from None


def frame(arb_id: int, size: int) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes(size), is_fd=True, bitrate_switch=True,
                       is_extended_id=False)


def pong(args) -> int:
    reply = frame(PONG_ID, args.pong_bytes)
    bus = open_bus(args.interface, args.channel, args.port)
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
    bus = open_bus(args.interface, args.channel, args.port)
    cmd = [sys.executable, __file__, "pong", "--interface", args.interface,
           "--channel", args.channel, "--pong-bytes", str(args.pong_bytes)]
    if args.port is not None:  # udp_multicast only: other interfaces have no port
        cmd += ["--port", str(args.port)]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    drain = threading.Thread(target=lambda: err_lines.extend(child.stderr), daemon=True)
    drain.start()

    def child_failed(what: str) -> PingError:
        child.wait(5)
        drain.join(2)
        lines = [ln.strip() for ln in err_lines if ln.strip()]
        errors = [ln for ln in lines if re.match(r"^[\w.]*(Error|Exception)\b", ln) or ": error: " in ln]
        last = (errors or lines)[-1:]
        return PingError(f"{what}: pong side exited with code {child.returncode}"
                         + (f" ({last[0]})" if last else ""))

    try:
        ready = _readline(child, args.give_up_s)
        if ready is None:
            raise PingError(f"pong side not ready within {args.give_up_s:g} s")
        if ready != "ready":  # its stdout ended: it is exiting
            raise child_failed("no pong side")
        out = frame(PING_ID, args.ping_bytes)
        rtts, lost = [], 0
        for _ in range(args.count + WARMUP):
            t0 = time.perf_counter()
            bus.send(out)
            answered_by = time.monotonic() + args.give_up_s
            while True:
                msg = bus.recv(0.05)
                if msg is None:  # a lost datagram (or the child is slow to start): ask again, if it lives
                    if child.poll() is not None:
                        raise child_failed("pong side died")
                    if time.monotonic() > answered_by:
                        raise PingError(f"no answer for {args.give_up_s:g} s ({len(rtts)} round trips done)")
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
            child.wait()
        bus.shutdown()
    rtts = sorted(rtts[WARMUP:])
    us = [r * 1e6 for r in rtts]
    print(json.dumps({"median_us": statistics.median(us), "p10_us": us[len(us) // 10],
                      "p90_us": us[len(us) * 9 // 10], "mean_us": statistics.fmean(us), "count": len(us),
                      "resent": lost, "ping_bytes": args.ping_bytes, "pong_bytes": args.pong_bytes,
                      "interface": args.interface, "channel": args.channel}))
    return 0


def _readline(child: subprocess.Popen, timeout: float) -> str | None:
    """The child's first stdout line (stripped; "" if its stdout ended), None if none came within ``timeout``."""
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(child.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return box[0].strip() if box else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("role", choices=("ping", "pong"))
    p.add_argument("--interface", default="localbus", help="default: localbus")
    p.add_argument("--channel", default=None, help="default: localbus a channel of its own, udp_multicast "
                   "239.74.163.2")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--count", type=int, default=20000)
    p.add_argument("--ping-bytes", type=int, default=20)
    p.add_argument("--pong-bytes", type=int, default=24)
    p.add_argument("--give-up-s", type=float, default=30.0, help="ping side: give up after this long without "
                   "an answer or without the pong side ready (default 30)")
    args = p.parse_args(argv)
    if args.channel is None:
        args.channel = {"localbus": f"bench-transport-{os.getpid()}",
                        "udp_multicast": "239.74.163.2"}.get(args.interface)
    if args.interface == "udp_multicast" and args.port is None:
        from hrg_wire.bus import free_udp_port
        args.port = free_udp_port()
    try:
        return ping(args) if args.role == "ping" else pong(args)
    except PingError as exc:
        print(f"bench_transport: error: {exc}", file=sys.stderr)
        return EXIT_USAGE if str(exc).startswith("cannot open") else EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
