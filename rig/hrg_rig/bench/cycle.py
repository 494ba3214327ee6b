"""Where a lock-step cycle goes: one ``hrg-run loop`` whose buses time-stamp every send and every frame
received (the shared monotonic clock of this host), then per cycle, as medians and percentiles:

- hop emulator -> controller: the emulator's ``send(pickoff k)`` entered -> the controller's ``recv`` returned it;
- controller reply: that ``recv`` returned -> its ``send(forcer k)`` entered (decode, E2E, PI step, encode);
- hop controller -> emulator: that send entered -> the emulator's ``recv`` returned it;
- emulator reply: that ``recv`` returned -> its ``send(pickoff k+1)`` entered (E2E, decode, plant step, encode);
- the ``send`` calls themselves (a send that wakes the peer on this CPU lasts until the peer yields it);
- each node's counters from its first send to its bus's shutdown (``getrusage``): CPU time (user, system)
  and context switches (voluntary: it slept; involuntary: it was preempted) per cycle.

With ``--cprofile`` a second run, under cProfile from each node's first send to its bus's shutdown: per node
the functions with the most own time, in µs per cycle (cProfile's overhead inflates every call alike: the
shares, not the sums, are the figure).

    python -m hrg_rig.bench.cycle [--duration-s S] [--cprofile] [hrg-run loop options ...]

Prints one JSON line per run.  The time stamps come from wrappers of ``can.BusABC.send`` / ``recv`` of the bus
the nodes open (and of localbus's ``send_frame`` / ``recv_frame``, which the nodes' ports use), installed by a
``sitecustomize`` module on the nodes' ``PYTHONPATH`` (nothing of the nodes is
changed); they add two clock reads per call.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pstats
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .record import emit, note

SITECUSTOMIZE = '''
import atexit, json, os, resource, time
import can
_dir, _ns = os.environ["HRG_CYCLE_TRACE"], time.monotonic_ns
_prof = None
if os.environ.get("HRG_CYCLE_CPROFILE"):
    import cProfile
    _prof = cProfile.Profile()
_rows, _use, _sent = [], [], set()
def _usage():
    u = resource.getrusage(resource.RUSAGE_SELF)
    return [u.ru_utime, u.ru_stime, u.ru_nvcsw, u.ru_nivcsw]
_bus = can.Bus
def _open(*args, **kwargs):
    bus = _bus(*args, **kwargs)
    send, recv, shutdown = bus.send, bus.recv, bus.shutdown
    def timed_send(msg, timeout=None):
        if not _use:
            _use.append(_usage())
            if _prof is not None:
                _prof.enable()
        _sent.add(msg.arbitration_id)
        if _prof is not None:
            return send(msg, timeout)
        t0 = _ns(); send(msg, timeout); _rows.append((0, msg.arbitration_id, t0, _ns()))
    def timed_recv(timeout=None):
        if _prof is not None:
            return recv(timeout)
        t0 = _ns(); m = recv(timeout)
        if m is not None:
            _rows.append((1, m.arbitration_id, t0, _ns()))
        return m
    def counted_shutdown():
        if _prof is not None:
            _prof.disable()
        if len(_use) == 1:
            _use.append(_usage())
        shutdown()
    bus.send, bus.recv, bus.shutdown = timed_send, timed_recv, counted_shutdown
    if hasattr(bus, "send_frame"):  # localbus's raw API (hrg_wire.port takes frames as their fields)
        send_frame, recv_frame = bus.send_frame, bus.recv_frame
        def timed_send_frame(arbitration_id, data, flags, timeout=None, dlc=None):
            if not _use:
                _use.append(_usage())
                if _prof is not None:
                    _prof.enable()
            _sent.add(arbitration_id)
            if _prof is not None:
                return send_frame(arbitration_id, data, flags, timeout, dlc)
            t0 = _ns(); send_frame(arbitration_id, data, flags, timeout, dlc)
            _rows.append((0, arbitration_id, t0, _ns()))
        def timed_recv_frame(timeout=None):
            if _prof is not None:
                return recv_frame(timeout)
            t0 = _ns(); f = recv_frame(timeout)
            if f is not None:
                _rows.append((1, f[0], t0, _ns()))
            return f
        bus.send_frame, bus.recv_frame = timed_send_frame, timed_recv_frame
    return bus
can.Bus = _open
def _save():
    base = os.path.join(_dir, str(os.getpid()))
    if _rows:
        __import__("numpy").save(base + ".npy", __import__("numpy").array(_rows))
    if len(_use) == 2:
        with open(base + ".json", "w") as f:
            json.dump({"sent": sorted(_sent), "usage": [b - a for a, b in zip(*_use)]}, f)
    if _prof is not None:
        _prof.dump_stats(base + ".prof")
atexit.register(_save)
'''
TOP = 12  # functions per node in the cProfile row


def instrumented_loop(duration_s: float, loop_args: list[str], cprofile: bool, tmp: Path) -> tuple[dict, dict]:
    """Run one instrumented hrg-run loop in ``tmp``: the emulator's results, and per node ("emulator",
    "controller") the files its sitecustomize wrote (``.npy`` time stamps, ``.json`` counters, ``.prof``)."""
    site, trace, out = tmp / "site", tmp / "trace", tmp / "out"
    site.mkdir()
    trace.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "HRG_CYCLE_TRACE": str(trace)}
    if cprofile:
        env["HRG_CYCLE_CPROFILE"] = "1"
    run = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "loop", "--out", str(out),
                          "--set", f"run.duration_s={duration_s:g}", "--set", "run.require_lock=false",
                          *loop_args], env=env, capture_output=True, text=True)
    if run.returncode not in (0, 4):
        raise RuntimeError(f"hrg-run exited {run.returncode}: {run.stderr.strip().splitlines()[-1:]}")
    from hrg_wire.contract import Contract
    pick = Contract.load().pickoff.frame_id
    nodes = {}
    for f in glob.glob(str(trace / "*.json")):
        info = json.loads(Path(f).read_text())
        nodes["emulator" if pick in info["sent"] else "controller"] = {"counters": info["usage"],
                                                                      "base": f[:-len(".json")]}
    return json.loads((out / "emulator.json").read_text()), nodes


def counters(nodes: dict, cycles: int) -> dict:
    """Per node: CPU time [us] and context switches, per cycle."""
    out = {}
    for name, n in nodes.items():
        user, system, vol, invol = n["counters"]
        out[name] = {"user_cpu_us": round(user / cycles * 1e6, 2), "system_cpu_us": round(system / cycles * 1e6, 2),
                     "voluntary_switches": round(vol / cycles, 3), "involuntary_switches": round(invol / cycles, 3)}
    return out


def time_stamps(emu: dict, nodes: dict) -> dict:
    """The cycle's parts from both nodes' time stamps (percentiles in us)."""
    from hrg_wire.contract import Contract
    c = Contract.load()
    pick, force = c.pickoff.frame_id, c.forcer.frame_id
    e, k = np.load(nodes["emulator"]["base"] + ".npy"), np.load(nodes["controller"]["base"] + ".npy")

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
    resent = emu["frames"]["resent"] + emu["frames"]["resent_startup"]
    # pickoff k pairs with the k-th forcer frame only without re-sends
    ok = resent == 0 and bool(np.all(parts["hop_emulator_to_controller"] > 0))
    return {"cycles": n, "consistent": ok, "resent": resent, "mean_cycle_us": emu["wall_s"] / emu["cycles"] * 1e6,
            **{f"{name}_us": {f"p{q}": round(float(np.percentile(v, q)) / 1e3, 2) for q in (10, 50, 90, 99)}
               for name, v in parts.items()}}


def profile(nodes: dict, cycles: int) -> dict:
    """Per node: cProfile's total own time per cycle and its :data:`TOP` functions by own time."""
    out = {}
    for name, n in nodes.items():
        st = pstats.Stats(n["base"] + ".prof").stats
        total = sum(v[2] for v in st.values())
        top = sorted(st.items(), key=lambda kv: -kv[1][2])[:TOP]
        out[name] = {"profiled_us_per_cycle": round(total / cycles * 1e6, 2), "top": [
            {"function": f"{Path(file).name}:{line}({func})" if line else func,
             "own_us_per_cycle": round(v[2] / cycles * 1e6, 2), "share": round(v[2] / total, 3),
             "calls_per_cycle": round(v[1] / cycles, 2)} for (file, line, func), v in top]}
    return out


def bench_cycle(a) -> None:
    """scripts/bench's rows: the instrumented lock-step loop (``cycle_profile``) and its cProfile
    (``cycle_cprofile``), each of ``a.lockstep_s`` simulated seconds, in a process of their own."""
    p = subprocess.run([sys.executable, "-m", "hrg_rig.bench.cycle", "--duration-s", str(a.lockstep_s),
                        "--cprofile"], capture_output=True, text=True, timeout=1800)
    lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.strip()]
    if p.returncode != 0 or len(lines) != 2:
        note(f"cycle profile failed: {p.stderr.strip().splitlines()[-1:]}")
        return
    emit("cycle_profile", interface="localbus", sim_s=a.lockstep_s, **lines[0])
    emit("cycle_cprofile", interface="localbus", sim_s=a.lockstep_s, **lines[1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hrg_rig.bench.cycle", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--cprofile", action="store_true", help="also a run under cProfile (a second JSON line)")
    args, loop_args = p.parse_known_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="hrg-cycle-") as tmp:
            emu, nodes = instrumented_loop(args.duration_s, loop_args, False, Path(tmp))
            print(json.dumps({**time_stamps(emu, nodes), "per_cycle": counters(nodes, emu["cycles"])}), flush=True)
        if args.cprofile:
            with tempfile.TemporaryDirectory(prefix="hrg-cycle-") as tmp:
                emu, nodes = instrumented_loop(args.duration_s, loop_args, True, Path(tmp))
                print(json.dumps({"cycles": emu["cycles"], "mean_cycle_us": emu["wall_s"] / emu["cycles"] * 1e6,
                                  **profile(nodes, emu["cycles"])}), flush=True)
    except (RuntimeError, KeyError, OSError) as exc:
        print(f"hrg_rig.bench.cycle: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
