"""Bare transport round trip for scripts/bench: a CAN FD ping-pong between two processes
(:mod:`hrg_wire.roundtrip`, which ``hrg-run latency`` measures with too).

    python scripts/bench_transport.py ping [--interface localbus|udp_multicast|socketcan] [--channel C]
                                          [--port P] [--count N]

Prints one JSON line with the round-trip statistics.  The ping side gives up with a one-line error and exit
code 1 when the pong side dies (or never becomes ready), or when no answer has come for ``--give-up-s``
seconds; a bus that cannot be opened is a one-line error and exit code 2.

Both sides open the bus the way the nodes do (``can.Bus`` with the nodes' defaults,
:func:`hrg_wire.bus.node_defaults`: localbus ``poll_us``, udp_multicast ``hop_limit=0``); frames a side
sent itself (udp_multicast loops them back) are skipped by id.  localbus gets a channel of its own per run
unless ``--channel`` names one; udp_multicast a free port.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from hrg_wire import roundtrip

EXIT_FAILED, EXIT_USAGE = 1, 2


def bus_options(args) -> tuple[dict, list[str]]:
    """The ping side's bus configuration and the same bus as python-can CLI options for the pong side."""
    cfg = {"interface": args.interface, "channel": args.channel, "fd": True}
    cli = ["--interface", args.interface, "--channel", args.channel, "--fd"]
    if args.interface == "udp_multicast":
        cfg.update(port=args.port, hop_limit=0)
        cli += ["--bus-kwargs", f"port={args.port}", "hop_limit=0"]
    return cfg, cli


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
        print(f"bench_transport: error: {exc}", file=sys.stderr)
        return EXIT_USAGE if str(exc).startswith("cannot open") else EXIT_FAILED
    us = sorted(x * 1e6 for x in r["rtt_s"])
    print(json.dumps({"median_us": statistics.median(us), "p10_us": us[len(us) // 10],
                      "p90_us": us[len(us) * 9 // 10], "mean_us": statistics.fmean(us), "count": len(us),
                      "resent": r["resent"], "ping_bytes": args.ping_bytes, "pong_bytes": args.pong_bytes,
                      "interface": args.interface, "channel": args.channel}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
