"""Bare transport round trip between two processes: a CAN FD ping-pong (:mod:`hrg_wire.roundtrip`, which
``hrg-run latency`` measures with too), nothing but python-can -- no codec, no plant, no controller: the
floor a lock-step cycle is compared with.

    python -m hrg_emulator.bench.transport ping [--interface localbus|udp_multicast|socketcan] [--channel C]
                                                [--port P] [--count N]
    (also as scripts/bench_transport.py)

Prints one JSON line with the round-trip statistics.  The ping side gives up with a one-line error and exit
code 1 when the pong side dies (or never becomes ready), or when no answer has come for ``--give-up-s``
seconds; a bus that cannot be opened is a one-line error and exit code 2.

Both sides open the bus the way the nodes do (``can.Bus`` with the nodes' defaults,
:func:`hrg_wire.bus.node_defaults`: localbus ``poll_us``, udp_multicast ``hop_limit=0``); frames a side
sent itself (udp_multicast loops them back) are skipped by id.  localbus gets a channel of its own per run
unless ``--channel`` names one; udp_multicast a free port.  :func:`rtt` runs it as a process of its own, for
scripts/bench (the bench's process, with everything it has measured in memory, is not the ping side).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from hrg_wire import roundtrip

from .record import note

EXIT_FAILED, EXIT_USAGE = 1, 2


def rtt(count: int, interface: str = "localbus", channel: str | None = None) -> dict | None:
    """One ping-pong of ``count`` round trips in a process of its own: its JSON line, None if it failed."""
    cmd = [sys.executable, "-m", "hrg_emulator.bench.transport", "ping", "--count", str(count),
           "--interface", interface]
    if channel is not None:
        cmd += ["--channel", channel]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        note(f"transport ping-pong failed: {p.stderr.strip().splitlines()[-1:]}")
        return None
    return json.loads(p.stdout.strip().splitlines()[-1])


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
    p.add_argument("role", choices=("ping",))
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
        from hrg_wire.bus import run_channel
        args.channel = {"localbus": run_channel(), "udp_multicast": "239.74.163.2"}.get(args.interface)
    if args.interface == "udp_multicast" and args.port is None:
        from hrg_wire.bus import free_udp_port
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
