"""Bare transport round trip between two processes: a CAN FD ping-pong (:mod:`hrg_rig.bench.roundtrip`, which
``hrg-run latency`` measures with too), nothing but python-can -- no codec, no plant, no controller: the
floor a lock-step cycle is compared with.

    python -m hrg_rig.bench.transport ping [--interface localbus|udp_multicast|socketcan] [--channel C]
                                                [--port P] [--count N]
    python -m hrg_rig.bench.transport floor [--count N] [--sleep]
    (also as scripts/bench_transport.py)

Prints one JSON line with the round-trip statistics.  The ping side gives up with a one-line error and exit
code 1 when the pong side dies (or never becomes ready), or when no answer has come for ``--give-up-s``
seconds; a bus that cannot be opened is a one-line error and exit code 2.

Both sides open the bus the way the nodes do (``can.Bus`` with the nodes' defaults,
:func:`hrg_node.bus.node_defaults`: localbus ``poll_us``, udp_multicast ``hop_limit=0``); frames a side
sent itself (udp_multicast loops them back) are skipped by id.  localbus gets a channel of its own per run
unless ``--channel`` names one; udp_multicast a free port.  ``floor`` is the same round trip over raw
AF_UNIX datagrams without python-can (:func:`floor`).  :func:`rtt` runs it as a process of its own, for
scripts/bench (the bench's process, with everything it has measured in memory, is not the ping side).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import time

from . import roundtrip
from .record import note

EXIT_FAILED, EXIT_USAGE = 1, 2


def rtt(count: int, interface: str = "localbus", channel: str | None = None) -> dict | None:
    """One ping-pong of ``count`` round trips in a process of its own: its JSON line, None if it failed."""
    cmd = ["ping", "--count", str(count), "--interface", interface]
    return _measured(cmd + (["--channel", channel] if channel is not None else []), "transport ping-pong", count)


def floor_rtt(count: int, poll: bool) -> dict | None:
    """:func:`floor` of ``count`` round trips in a process of its own: its JSON line, None if it failed."""
    return _measured(["floor", "--count", str(count)] + ([] if poll else ["--sleep"]), "transport floor", count)


def _measured(args: list[str], what: str, count: int) -> dict | None:
    """This module run with ``args`` as a process of its own: its JSON line, with the context switches of
    both its processes per round trip (``getrusage`` of the children: voluntary = a side slept, involuntary
    = it was preempted; start-up included, a few hundred in all)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-m", "hrg_rig.bench.transport", *args], capture_output=True,
                       text=True, timeout=600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        note(f"{what} failed: {p.stderr.strip().splitlines()[-1:]}")
        return None
    n = count + roundtrip.WARMUP
    return {**json.loads(p.stdout.strip().splitlines()[-1]),
            "voluntary_switches_per_rtt": round((after.ru_nvcsw - before.ru_nvcsw) / n, 3),
            "involuntary_switches_per_rtt": round((after.ru_nivcsw - before.ru_nivcsw) / n, 3)}


def floor(count: int, poll: bool, ping_bytes: int = 20, pong_bytes: int = 24) -> list[float]:
    """Round trips [s] of a ``ping_bytes`` datagram out and a ``pong_bytes`` one back between this process and
    a forked child over a pair of AF_UNIX datagram sockets, as localbus carries frames but without python-can
    or localbus (no Message, no packing, no members): the floor of a round trip between two Python processes
    on this host.  ``poll``: each side polls its socket, yielding the CPU between tries, as localbus's
    ``poll_us`` does (unbounded here); else it sleeps in ``recv``."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)

    def receive(sock: socket.socket) -> bytes:
        if not poll:
            return sock.recv(256)
        while True:
            try:
                return sock.recv(256, socket.MSG_DONTWAIT)
            except BlockingIOError:
                os.sched_yield()

    pid = os.fork()
    if pid == 0:  # the pong side: answer until the empty datagram
        a.close()
        reply = bytes(pong_bytes)
        while receive(b):
            b.send(reply)
        os._exit(0)
    b.close()
    out, rtts, now = bytes(ping_bytes), [], time.perf_counter
    for _ in range(count + roundtrip.WARMUP):
        t0 = now()
        a.send(out)
        receive(a)
        rtts.append(now() - t0)
    a.send(b"")
    os.waitpid(pid, 0)
    a.close()
    return rtts[roundtrip.WARMUP:]


def parts(count: int, repeat: int) -> dict[str, float]:
    """Per call [us], in one process, warm, nobody waiting (no wake-up in any figure): what a localbus frame
    costs each side -- ``send`` of a 20-byte CAN FD frame to one member (the nodes' bus options), ``recv``
    of a frame already queued, the datagram's ``wire.pack`` / ``wire.unpack`` (the latter builds the
    python-can Message), and the same send + receive of raw AF_UNIX datagrams (the syscalls alone)."""
    import can

    from can_localbus import wire
    from hrg_node.bus import node_defaults, open_bus_config, run_channel

    from .cores import timed
    cfg = node_defaults({"interface": "localbus", "channel": run_channel(), "fd": True})
    tx, rx = open_bus_config(cfg), open_bus_config(cfg)
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        msg = roundtrip.frame(roundtrip.PING_ID, 20)
        datagram = wire.pack(msg, time.time())
        sends, recvs, now = [], [], time.perf_counter
        for _ in range(count * repeat):  # one frame queued at a time: each call timed alone
            t0 = now()
            tx.send(msg)
            t1 = now()
            got = rx.recv(0.0)
            sends.append(t1 - t0)
            recvs.append(now() - t1)
            if got is None:
                raise RuntimeError("localbus: a frame sent in this process was not received")
        out = {"localbus_send_us": statistics.median(sends) * 1e6, "localbus_recv_us": statistics.median(recvs) * 1e6}
        out["wire_pack_us"] = timed(lambda: wire.pack(msg, time.time()), count, repeat)[0] * 1e6
        out["wire_unpack_us"] = timed(lambda: wire.unpack(datagram, "c"), count, repeat)[0] * 1e6
        out["message_us"] = timed(lambda: can.Message(arbitration_id=0x100, data=datagram[16:], is_fd=True,
                                                      bitrate_switch=True, is_extended_id=False), count, repeat)[0] * 1e6
        out["raw_send_recv_us"] = timed(lambda: (a.send(datagram), b.recv(256, socket.MSG_DONTWAIT)),
                                        count, repeat)[0] * 1e6
        return out
    finally:
        tx.shutdown()
        rx.shutdown()
        a.close()
        b.close()


def bus_options(args) -> tuple[dict, list[str]]:
    """The ping side's bus configuration and the same bus as python-can CLI options for the pong side."""
    cfg = {"interface": args.interface, "channel": args.channel, "fd": True}
    cli = ["--interface", args.interface, "--channel", args.channel, "--fd"]
    if args.interface == "udp_multicast":
        cfg.update(port=args.port, hop_limit=0)
        cli += ["--bus-kwargs", f"port={args.port}", "hop_limit=0"]
    return cfg, cli


def main(argv=None, prog: str = "bench_transport") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("role", choices=("ping", "floor"), help="ping: a bus's round trip against a pong process; "
                   "floor: raw AF_UNIX datagrams, no python-can (:func:`floor`)")
    p.add_argument("--sleep", action="store_true", help="floor: sleep in recv instead of polling")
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
    if args.role == "floor":
        stats = roundtrip.percentiles_us(floor(args.count, not args.sleep, args.ping_bytes, args.pong_bytes),
                                         which=(10, 50, 90, 99))
        print(json.dumps({"median_us": stats.pop("p50_us"), **stats, "poll": not args.sleep,
                          "ping_bytes": args.ping_bytes, "pong_bytes": args.pong_bytes}))
        return 0
    if args.channel is None:
        from hrg_node.bus import run_channel
        args.channel = {"localbus": run_channel(), "udp_multicast": "239.74.163.2"}.get(args.interface)
    if args.interface == "udp_multicast" and args.port is None:
        from hrg_node.bus import free_udp_port
        args.port = free_udp_port()
    cfg, cli = bus_options(args)
    try:
        r = roundtrip.ping(cfg, cli, args.count, args.ping_bytes, args.pong_bytes, args.give_up_s)
    except roundtrip.PingError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE if str(exc).startswith("cannot open") else EXIT_FAILED
    stats = roundtrip.percentiles_us(r["rtt_s"], which=(10, 50, 90, 99))
    print(json.dumps({"median_us": stats.pop("p50_us"), **stats, "resent": r["resent"],
                      "ping_bytes": args.ping_bytes, "pong_bytes": args.pong_bytes, "interface": args.interface,
                      "channel": args.channel}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
