"""``hrg-run``: the test harness's command line, a thin dispatcher to one module per subcommand.

Subcommands (:mod:`hrg_rig.commands`, each with ``add_parser(subparsers)`` and its run function)
  loop         closed loop, emulator + controller as two processes on the chosen bus (:mod:`.runner`)
  paper        every simulation of section 5 of the paper, over the bus
  conformance  a firmware against the contract of docs/firmware.md, one probe per clause
  campaign     Monte Carlo campaigns of the in-process core (:mod:`.campaign`)
  characterise a gyro test lab: IEEE Std 1431's procedures and a report (:mod:`.characterise`)
  dbc-report   worst-case bus load of a DBC at its declared cycle times, and its headroom
  latency      loop latency of a firmware in real time at 1, 2, 4 kHz, and the latency budget
  decode       a bus log as physical signals per cycle (CSV) and the loops plot
  replay       a log's pickoff frames fed to a firmware, its answers compared with the recording

The signal handlers (:mod:`hrg_node.signals`) come first, the rest is loaded after them: a signal while the
modules load is an interrupt like any other (exit 130, one line).
"""

from __future__ import annotations

import argparse
import sys

from hrg_node import signals

from .pair import PROG


def build_parser() -> argparse.ArgumentParser:
    from hrg_node import provenance

    from .commands import campaign, characterise, conformance, dbc_report, decode, latency, loop, paper, replay

    p = argparse.ArgumentParser(prog=PROG, description="hrg-hil harness: emulator and controller as two "
                                "processes on one CAN bus.")
    provenance.add_version_argument(p, PROG)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in (loop, paper, conformance, campaign, characterise, dbc_report, latency, decode, replay):
        command.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        signals.install()
        from hrg_node.cli import guarded
    except KeyboardInterrupt:  # before guarded could be loaded
        print(f"{PROG}: interrupted ({signals.reason() or 'SIGINT'})", file=sys.stderr)
        return signals.EXIT_INTERRUPTED
    return guarded(PROG, lambda: _dispatch(argv))


def _dispatch(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
