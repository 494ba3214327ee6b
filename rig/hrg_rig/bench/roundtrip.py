"""Bare transport round trip: a CAN FD ping-pong between two processes, nothing but python-can -- no codec,
no plant, no controller: the floor a control cycle is compared with (``scripts/bench``, ``hrg-run latency``).

The ping side (:func:`ping`, this process) starts the pong side as a child process on the same bus
(``python -m hrg_rig.bench.roundtrip pong`` with python-can's bus options), sends a ``ping_bytes``-byte frame
(id 0x100, as HRG_PICKOFF) and waits for the ``pong_bytes``-byte answer (id 0x110, as HRG_FORCER), ``count``
times after :data:`WARMUP` round trips; frames of other ids (a stock udp_multicast bus's echoes of this
side's own frames) are skipped.  A lost frame is asked for again every :data:`RESEND_S`.

Failures are one line (:class:`PingError`): the pong side dying or never ready, no answer for
``give_up_s``, a bus that cannot be opened.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import threading
import time
from typing import Any

import can
import numpy as np

from hrg_node.bus import BusError, add_bus_arguments, bus_config, node_defaults, open_bus_config

PING_ID, PONG_ID, STOP_ID = 0x100, 0x110, 0x1FF
WARMUP = 200
RESEND_S = 0.05
PONG_IDLE_S = 10.0   # the pong side exits after this long without a frame


class PingError(Exception):
    """The ping-pong could not be done; the message is one line."""


def open_bus(cfg: dict[str, Any]) -> can.BusABC:
    """The bus of ``cfg``, as the nodes open it (with :func:`hrg_node.bus.node_defaults`)."""
    try:
        return open_bus_config(node_defaults(cfg))
    except BusError as exc:  # hrg_node.bus's one line, which names the bus as the nodes say it
        raise PingError(str(exc)) from None


def frame(arb_id: int, size: int) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes(size), is_fd=True, bitrate_switch=True,
                       is_extended_id=False)


def pong(bus: can.BusABC, pong_bytes: int) -> int:
    """Answer every ping until the stop frame or :data:`PONG_IDLE_S` of silence."""
    reply = frame(PONG_ID, pong_bytes)
    print("ready", flush=True)
    while True:
        msg = bus.recv(PONG_IDLE_S)
        if msg is None or msg.arbitration_id == STOP_ID:
            return 0
        if msg.arbitration_id == PING_ID:
            bus.send(reply)


def ping(cfg: dict[str, Any], pong_bus_args: list[str], count: int, ping_bytes: int = 20, pong_bytes: int = 24,
         give_up_s: float = 30.0) -> dict[str, Any]:
    """Round trips on the bus of ``cfg`` against a pong side started with ``pong_bus_args`` (python-can's
    CLI options for the same bus): ``rtt_s`` (each, after the warm-up), ``resent`` (frames asked for again)."""
    bus = open_bus(cfg)
    cmd = [sys.executable, "-m", "hrg_rig.bench.roundtrip", "pong", "--pong-bytes", str(pong_bytes),
           *pong_bus_args]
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
        ready = _readline(child, give_up_s)
        if ready is None:
            raise PingError(f"pong side not ready within {give_up_s:g} s")
        if ready != "ready":  # its stdout ended: it is exiting
            raise child_failed("no pong side")
        out = frame(PING_ID, ping_bytes)
        rtts, lost = [], 0
        for _ in range(count + WARMUP):
            t0 = time.perf_counter()
            bus.send(out)
            answered_by = time.monotonic() + give_up_s
            while True:
                msg = bus.recv(RESEND_S)
                if msg is None:  # a lost datagram (or the child is slow to start): ask again, if it lives
                    if child.poll() is not None:
                        raise child_failed("pong side died")
                    if time.monotonic() > answered_by:
                        raise PingError(f"no answer for {give_up_s:g} s ({len(rtts)} round trips done)")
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
    return {"rtt_s": rtts[WARMUP:], "resent": lost, "ping_bytes": ping_bytes, "pong_bytes": pong_bytes}


def percentiles_us(rtt_s: list[float], which=(10, 50, 90, 99, 99.9)) -> dict[str, float]:
    """Percentiles (and max, mean) of round trips given in [s], in [us]."""
    us = np.asarray(rtt_s, float) * 1e6
    out = {f"p{p:g}_us": float(v) for p, v in zip(which, np.percentile(us, which))}
    out.update(max_us=float(us.max()), mean_us=float(us.mean()), count=int(us.size))
    return out


def _readline(child: subprocess.Popen, timeout: float) -> str | None:
    """The child's first stdout line (stripped; "" if its stdout ended), None if none came within ``timeout``."""
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(child.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return box[0].strip() if box else None


def main(argv: list[str] | None = None) -> int:
    """The pong side: ``python -m hrg_rig.bench.roundtrip pong [--pong-bytes N] [python-can bus options]``."""
    p = argparse.ArgumentParser(prog="hrg_rig.bench.roundtrip", description="the pong side of a round-trip "
                                "measurement (started by the ping side)")
    p.add_argument("role", choices=("pong",))
    p.add_argument("--pong-bytes", type=int, default=24)
    add_bus_arguments(p)
    args = p.parse_args(argv)
    try:
        bus = open_bus(bus_config(args))
    except PingError as exc:
        print(f"hrg_rig.bench.roundtrip: error: {exc}", file=sys.stderr)
        return 2
    try:
        return pong(bus, args.pong_bytes)
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
