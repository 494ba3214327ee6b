#!/usr/bin/env python3
"""Put a firmware that speaks frames as text lines on its stdin / stdout (``hrg_firmware --stdio``) on any
python-can bus: every frame received from the bus goes to the firmware's stdin, every line it writes is sent.

    python can_bridge.py "FIRMWARE COMMAND" [python-can bus options]
    python can_bridge.py "out/firmware_c/hrg_firmware --stdio" -i localbus -c bench1 --fd

The lines are can-utils' compact log format (``candump -L``, ``cansend``): ``ID##F<hex>`` for CAN FD (F the
flags digit, 1 = bit-rate switch), ``ID#<hex>`` for classic CAN, 3 hex digits of id for 11 bit, 8 for 29.
Error and remote frames are not passed on.  The bus options are python-can's, appended as ``hrg-run
conformance --firmware`` appends them; without any, python-can's configuration, then localbus on channel
``hrg`` (docs/firmware.md section 7); on ``udp_multicast`` a missing ``hop_limit`` is 0.  The bridge exits
with the firmware's exit code (2 when the bus cannot be opened, 130 interrupted).  python-can and the
standard library only.
"""
from __future__ import annotations

import argparse
import shlex
import signal
import subprocess
import sys
import threading

import can
import can.cli

PROG = "can_bridge"


def to_line(msg: can.Message) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_fd:
        return f"{ident}##{int(msg.bitrate_switch) | 2 * int(msg.error_state_indicator):X}{msg.data.hex().upper()}\n"
    return f"{ident}#{msg.data.hex().upper()}\n"


def from_line(line: str) -> can.Message | None:
    ident, sep, rest = line.strip().partition("#")
    try:
        fd = rest.startswith("#")
        flags = int(rest[1], 16) if fd else 0
        data = bytes.fromhex(rest[2:] if fd else rest)
        return can.Message(arbitration_id=int(ident, 16), is_extended_id=len(ident) > 3, is_fd=fd,
                           bitrate_switch=bool(flags & 1), error_state_indicator=bool(flags & 2), data=data)
    except (ValueError, IndexError):
        return None


def open_bus(ns: argparse.Namespace) -> can.BusABC:
    if "interface" not in ns and not can.util.load_config().get("interface"):
        ns.interface = "localbus"
        if "channel" not in ns:
            ns.channel = "hrg"
    ns.bus_kwargs = dict(getattr(ns, "bus_kwargs", {}) or {})
    if getattr(ns, "interface", None) == "udp_multicast":
        ns.bus_kwargs.setdefault("hop_limit", 0)   # nothing leaves the host
    if "fd" not in ns:
        ns.fd = True                               # the contract is CAN FD only
    return can.cli.create_bus_from_namespace(ns)


def pump_bus_to_firmware(bus: can.BusABC, child: subprocess.Popen, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            msg = bus.recv(0.2)
        except can.CanError:
            continue
        if msg is None or msg.is_error_frame or msg.is_remote_frame:
            continue
        try:
            child.stdin.write(to_line(msg))
            child.stdin.flush()
        except (BrokenPipeError, ValueError):   # the firmware is gone
            return


class Parser(argparse.ArgumentParser):
    def error(self, message):
        """Bad input: one line, exit 2."""
        self.exit(2, f"{PROG}: error: {message}\n")


def main(argv=None) -> int:
    p = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("firmware", help="the firmware's command line (one argument)")
    can.cli.add_bus_arguments(p)
    args = p.parse_args(argv)
    cmd = shlex.split(args.firmware)
    if not cmd:
        p.error("the firmware's command line is empty")
    try:
        bus = open_bus(args)
    except Exception as exc:
        p.error(f"cannot open bus: {exc.__cause__ or exc}")
    try:
        child = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    except OSError as exc:
        bus.shutdown()
        p.error(f"cannot start {cmd[0]}: {exc.strerror}")
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, lambda signum, frame: child.send_signal(signum))
    stop = threading.Event()
    pump = threading.Thread(target=pump_bus_to_firmware, args=(bus, child, stop), daemon=True)
    pump.start()
    bad = 0
    try:
        for line in child.stdout:
            msg = from_line(line)
            if msg is None:
                bad += 1
                if bad <= 5:
                    print(f"{PROG}: not a frame from the firmware: {line.strip()[:80]!r}", file=sys.stderr)
                continue
            try:
                bus.send(msg)
            except can.CanError as exc:
                print(f"{PROG}: send failed: {exc}", file=sys.stderr)
        rc = child.wait()
        return 128 - rc if rc < 0 else rc   # killed by a signal: 128 + its number, as a shell says
    finally:
        stop.set()
        pump.join(timeout=2)
        if child.stdin:
            try:
                child.stdin.close()
            except BrokenPipeError:
                pass
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
