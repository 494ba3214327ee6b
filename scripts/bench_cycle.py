"""Where a lock-step cycle goes, for scripts/bench: one ``hrg-run loop`` whose buses time-stamp every send and
every frame received (the shared monotonic clock of this host), then per cycle, as medians and percentiles:

- hop emulator -> controller: the emulator's ``send(pickoff k)`` entered -> the controller's ``recv`` returned it;
- controller reply: that ``recv`` returned -> its ``send(forcer k)`` entered (decode, E2E, PI step, encode);
- hop controller -> emulator: that send entered -> the emulator's ``recv`` returned it;
- emulator reply: that ``recv`` returned -> its ``send(pickoff k+1)`` entered (E2E, decode, plant step, encode);
- the ``send`` calls themselves (a send that wakes the peer on this CPU lasts until the peer yields it).

    python scripts/bench_cycle.py [--duration-s S] [hrg-run loop options ...]

Prints one JSON line.  The time stamps come from wrappers of ``can.BusABC.send`` / ``recv`` of the bus class
the nodes open, installed by a ``sitecustomize`` module on the nodes' ``PYTHONPATH`` (nothing of the nodes
is changed); they add two clock reads per call.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SITECUSTOMIZE = '''
import atexit, os, time
import can
_rows, _ns = [], time.monotonic_ns
_bus = can.Bus
def _open(*args, **kwargs):
    bus = _bus(*args, **kwargs)
    send, recv = bus.send, bus.recv
    def timed_send(msg, timeout=None):
        t0 = _ns(); send(msg, timeout); _rows.append((0, msg.arbitration_id, t0, _ns()))
    def timed_recv(timeout=None):
        t0 = _ns(); m = recv(timeout)
        if m is not None:
            _rows.append((1, m.arbitration_id, t0, _ns()))
        return m
    bus.send, bus.recv = timed_send, timed_recv
    return bus
can.Bus = _open
atexit.register(lambda: _rows and __import__("numpy").save(
    os.path.join(os.environ["HRG_CYCLE_TRACE"], f"{os.getpid()}.npy"), __import__("numpy").array(_rows)))
'''


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=20.0)
    args, loop_args = p.parse_known_args(argv)
    from hrg_wire.contract import Contract
    c = Contract.load()
    pick, force = c.pickoff.frame_id, c.forcer.frame_id
    with tempfile.TemporaryDirectory(prefix="hrg-cycle-") as tmp:
        site, trace, out = Path(tmp, "site"), Path(tmp, "trace"), Path(tmp, "out")
        site.mkdir()
        trace.mkdir()
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
               "HRG_CYCLE_TRACE": str(trace)}
        run = subprocess.run([sys.executable, "-m", "hrg_emulator.harness", "loop", "--out", str(out),
                              "--set", f"run.duration_s={args.duration_s:g}", "--set", "run.require_lock=false",
                              *loop_args], env=env, capture_output=True, text=True)
        if run.returncode not in (0, 4):
            print(f"bench_cycle: error: hrg-run exited {run.returncode}: {run.stderr.strip().splitlines()[-1:]}",
                  file=sys.stderr)
            return 1
        emu_results = json.loads((out / "emulator.json").read_text())
        nodes = {}
        for f in glob.glob(str(trace / "*.npy")):
            a = np.load(f)
            sent = set(a[a[:, 0] == 0, 1])
            nodes["emulator" if pick in sent else "controller"] = a
    e, k = nodes["emulator"], nodes["controller"]

    def rows(a, kind, arb):
        return a[(a[:, 0] == kind) & (a[:, 1] == arb)]

    e_send, e_recv, c_recv, c_send = rows(e, 0, pick), rows(e, 1, force), rows(k, 1, pick), rows(k, 0, force)
    n = min(len(e_send) - 1, len(e_recv), len(c_recv), len(c_send))
    parts = {
        "cycle": e_send[1:n + 1, 2] - e_send[:n, 2],
        "hop_emulator_to_controller": c_recv[:n, 3] - e_send[:n, 2],
        "controller_reply": c_send[:n, 2] - c_recv[:n, 3],
        "hop_controller_to_emulator": e_recv[:n, 3] - c_send[:n, 2],
        "emulator_reply": e_send[1:n + 1, 2] - e_recv[:n, 3],
        "emulator_send_call": e_send[:n, 3] - e_send[:n, 2],
        "controller_send_call": c_send[:n, 3] - c_send[:n, 2],
    }
    resent = emu_results["frames"]["resent"] + emu_results["frames"]["resent_startup"]
    # pickoff k pairs with the k-th forcer frame only without re-sends
    ok = resent == 0 and bool(np.all(parts["hop_emulator_to_controller"] > 0))
    print(json.dumps({
        "cycles": n, "consistent": ok, "resent": resent, "mean_cycle_us": emu_results["wall_s"] / emu_results["cycles"] * 1e6,
        **{f"{name}_us": {f"p{q}": round(float(np.percentile(v, q)) / 1e3, 2) for q in (10, 50, 90, 99)}
           for name, v in parts.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
