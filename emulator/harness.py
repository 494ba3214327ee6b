"""``hrg-run``: the test harness.  Starts the emulator and the controller as separate OS processes on
one bus, waits for them, and collects their results into ``OUT/summary.json`` and ``OUT/loops.png``.

Subcommands
  loop        closed loop, emulator + controller, on the chosen bus (default: embedded localbus, on a
              channel of its own)
  paper       every simulation of section 5 of the paper, over the bus (:mod:`.paper`)
  conformance a firmware against the contract of docs/firmware.md, one probe per clause (:mod:`.conformance`)
  dbc-report  worst-case bus load of a DBC at its declared cycle times

The harness reads the controller's results only as files; it imports nothing of ``hrg_controller``.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hrg_wire import busload, headroom, preflight, quantisation, scenario
from hrg_wire.bus import (EMBEDDED_INTERFACE, UDP_MULTICAST, BusError, add_bus_arguments, bus_config,
                          check_bus_config, free_udp_port, probe_bus, run_channel)
from hrg_wire.cli import (EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNLOCKED, EXIT_USAGE, OutputError, guarded,
                          raise_on_signals, write_json)
from hrg_wire.contract import Contract, ContractError
from hrg_wire.scenario import ScenarioError

from .config import resolve_emulator

PROG = "hrg-run"

# Convergence criteria of the closed loop (issue "Closed loop over CAN"): E within 0.5 % of E_cmd,
# Q within 5e-4 of Q_cmd, |Li| below 1e-4, theta held within 0.1 deg of its command.
E_REL_TOL = 5e-3
Q_ABS_TOL = 5e-4
LI_ABS_TOL = 1e-4
THETA_TOL_DEG = 0.1

CHILD_GRACE_S = 5.0  # a node that outlives its peer's failure (or an interrupt) by this long is terminated
LOCK_FILE = ".hrg-run.lock"  # in OUT: held while a run writes there, so no two runs share files

# Set when hrg-run is interrupted (SIGINT, SIGTERM, SIGHUP): every supervised run stops its nodes.
STOP = threading.Event()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="hrg-hil harness: emulator and controller as two "
                                "processes on one CAN bus.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    loop = sub.add_parser("loop", help="run the closed loop (emulator + controller processes)",
                          description="Run the closed loop: hrg-emulator and hrg-controller as separate "
                          "processes on one bus.")
    loop.add_argument("--scenario", metavar="TOML", help="scenario file (default: Table-1 defaults)")
    loop.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="override a scenario key (repeatable), e.g. --set run.duration_s=20")
    loop.add_argument("--dbc", metavar="PATH", help="DBC contract for both nodes (default: bundled hrg.dbc)")
    loop.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    loop.add_argument("--log", metavar="FILE", help="bus log written by the emulator node (all frames it "
                      "sends and receives), format by extension (.asc, .blf, .csv, .log, ...); a bare file "
                      "name goes into --out")
    add_bus_arguments(loop)

    from .paper import build_parser as paper_parser
    paper_parser(sub)
    add_bus_arguments(sub.choices["paper"])

    from .conformance import add_parser as conformance_parser
    conformance_parser(sub)
    add_bus_arguments(sub.choices["conformance"])

    rep = sub.add_parser("dbc-report", help="worst-case bus load of a DBC, and its headroom for a scenario",
                         description="Bits per frame with worst-case stuffing and the bus load at the DBC's "
                         "cycle times (GenMsgCycleTimeUs, else GenMsgCycleTime); then, per signal, what the "
                         "scenario puts on it against its range and step (headroom), and the cycle counters. "
                         "Exit 2 if a signal or counter cannot carry the scenario.")
    rep.add_argument("dbc", nargs="?", metavar="DBC", help="DBC file (default: the bundled hrg.dbc)")
    rep.add_argument("--cycle-hz", type=float, metavar="HZ",
                     help="control rate to assume for the pickoff and forcer frames instead of the DBC's")
    rep.add_argument("--nominal-bitrate", type=int, metavar="BIT/S", help="default: the DBC's Baudrate")
    rep.add_argument("--data-bitrate", type=int, metavar="BIT/S", help="default: the DBC's BaudrateCANFD")
    rep.add_argument("--json", action="store_true", help="print the report as JSON")
    rep.add_argument("--scenario", metavar="TOML", help="scenario whose values the signals must carry "
                     "(headroom; default: Table 1)")
    rep.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario key (repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    raise_on_signals()
    args = build_parser().parse_args(argv)
    if args.command == "dbc-report":
        return guarded(PROG, lambda: dbc_report(args))
    if args.command == "paper":
        from .paper import run_paper
        return guarded(PROG, lambda: run_paper(args))
    if args.command == "conformance":
        from .conformance import main_args_check, run_conformance
        return main_args_check(args) or guarded(PROG, lambda: run_conformance(args))
    return guarded(PROG, lambda: run_loop(args))


# -- dbc-report -----------------------------------------------------------------------------------------
def dbc_report(args: argparse.Namespace) -> int:
    flat = scenario.load(args.scenario, args.overrides)
    ctl = start_controller_check({"": flat})
    try:
        emu_cfg = resolve_emulator(flat)
        contract = Contract.load(args.dbc)
        ctl_cfg = finish_controller_check(ctl)[""]
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
    cfg = {**emu_cfg, **ctl_cfg}
    rows, counters = headroom.report(contract, cfg), headroom.counter_problems(contract)
    override = None
    if args.cycle_hz is not None:
        if not args.cycle_hz > 0:
            print(f"{PROG}: error: --cycle-hz must be > 0, got {args.cycle_hz:g}", file=sys.stderr)
            return EXIT_USAGE
        us = 1e6 / args.cycle_hz
        override = {contract.pickoff.name: us, contract.forcer.name: us}
    try:
        report = busload.bus_load_report(contract.db, args.nominal_bitrate, args.data_bitrate, override)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    report["quantisation_drift_deg_h"] = drift = quantisation.drift_bound_deg_h(contract)
    report["headroom"] = {"signals": rows, "counter_problems": counters}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(busload.format_report(report))
        print(f"wire quantisation, worst-case pattern-angle drift at Table 1 (E=0.1): pickoff LSB "
              f"{drift['pickoff_lsb']:g} -> {drift['pickoff_deg_h']:.4f} deg/h, forcer LSB {drift['forcer_lsb']:g} -> "
              f"{drift['forcer_deg_h']:.4f} deg/h, total {drift['total_deg_h']:.4f} deg/h")
        print("what the scenario puts on each signal (headroom = range / need):")
        print(headroom.format_report(rows, counters))
    headroom.check(contract, cfg)  # the first signal that cannot carry the run: one error line, exit 2
    return EXIT_OK


# -- loop ----------------------------------------------------------------------------------------------
def child_bus_args(ns: argparse.Namespace) -> tuple[list[str], dict[str, Any]]:
    """Command-line bus options for the two nodes, and the configuration they resolve to.

    With the embedded default (or any localbus without -c/--channel) the run gets a channel of its own,
    with udp_multicast without a port a free port of its own, so parallel runs never hear each other.
    """
    cfg = bus_config(ns)
    effective = check_bus_config(cfg)  # what can.Bus would see: flags over config files and CAN_* variables
    interface = effective.get("interface")
    if interface == "virtual":
        raise BusError("the virtual interface only connects buses inside one process; for two processes "
                       "use localbus (the default), udp_multicast or socketcan")
    if interface not in (EMBEDDED_INTERFACE, UDP_MULTICAST):
        probe_bus(cfg)  # drivers, devices, permissions of a real interface: opened and closed once, here
    kwargs = dict(getattr(ns, "bus_kwargs", {}) or {})
    # however the bus was named (flag, config file, CAN_* variables), a run gets a channel / port of its own
    # unless the command line gives one: parallel runs never hear each other
    if interface == EMBEDDED_INTERFACE and "channel" not in ns:
        cfg["channel"] = run_channel()
    if interface == UDP_MULTICAST and "port" not in kwargs:
        kwargs["port"] = cfg["port"] = free_udp_port()
    if "hop_limit" in cfg:
        kwargs["hop_limit"] = cfg["hop_limit"]
    out: list[str] = []
    if cfg.get("interface"):
        out += ["--interface", str(cfg["interface"])]
    if cfg.get("channel") is not None:
        out += ["--channel", str(cfg["channel"])]
    for key, flag in (("bitrate", "--bitrate"), ("data_bitrate", "--data-bitrate")):
        if key in ns:
            out += [flag, str(getattr(ns, key))]
    if cfg.get("fd"):
        out.append("--fd")
    if kwargs:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in kwargs.items())]
    return out, cfg


def run_loop(args: argparse.Namespace) -> int:
    flat = scenario.load(args.scenario, args.overrides)
    code, summary = run_pair(flat, Path(args.out), args, dbc=args.dbc, log=args.log)
    if summary is not None:
        _print_summary(summary, Path(args.out))
    return code


def run_pair(flat: dict[str, Any], out: Path, bus_ns: argparse.Namespace, dbc: str | None = None,
             log: str | None = None, quiet: bool = False, plot: bool = True) -> tuple[int, dict[str, Any] | None]:
    """One closed-loop run: both nodes as processes on a bus of their own; results in ``out``.

    Returns (exit code, summary); the summary is None when a node refused its input (exit code 2)."""
    checked = validate_runs({"": flat}, bus_ns, dbc, out=out, log=log)
    emu_cfg, bus_args, bus_cfg = checked.emulator[""], checked.bus_args, checked.bus_cfg
    with exclusive(out):
        return _run_pair(flat, emu_cfg, out, bus_args, bus_cfg, dbc, log, quiet, plot)


def exclusive(out: Path):
    """Hold ``OUT/.hrg-run.lock`` for the run: a second run on the same folder is refused (one line)."""
    import contextlib

    @contextlib.contextmanager
    def held():
        try:
            out.mkdir(parents=True, exist_ok=True)
            fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError(f"--out {out}: {exc.strerror}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                raise OutputError(f"--out {out}: another hrg-run (pid {other}) is writing there; give each run "
                                  f"its own folder") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            yield
        finally:
            os.close(fd)
    return held()


def _run_pair(flat, emu_cfg, out: Path, bus_args, bus_cfg, dbc, log, quiet, plot):
    scen_path = out / "scenario.toml"
    scen_path.write_text(scenario.to_toml(flat))

    common = ["--scenario", str(scen_path), *bus_args]
    if dbc:
        common += ["--dbc", dbc]
    emu_cmd = [sys.executable, "-m", "hrg_emulator.cli", *common, "--results", str(out / "emulator.json"),
               "--trace", str(out / "emulator_trace.npz")]
    if quiet:
        emu_cmd.append("--quiet")
    if log:
        emu_cmd += ["--log", str(log_path(out, log))]
    ctl_cmd = [sys.executable, "-m", "hrg_controller.cli", *common, "--quiet",
               "--results", str(out / "controller.json"), "--trace", str(out / "controller_trace.npz")]
    for stale in ("emulator.json", "controller.json", "summary.json", "loops.png", "emulator_trace.npz",
                  "controller_trace.npz"):
        (out / stale).unlink(missing_ok=True)

    if not quiet:
        print(f"{PROG}: {emu_cfg['run.duration_s']:g} s at {emu_cfg['run.cycle_hz']:g} Hz, {emu_cfg['run.mode']}, "
              f"bus {bus_cfg.get('interface')} {bus_cfg.get('channel', '')}"
              f"{' port ' + str(bus_cfg['port']) if 'port' in bus_cfg else ''} -> {out}/", file=sys.stderr,
              flush=True)
    t0 = time.perf_counter()
    codes = supervise({"controller": ctl_cmd, "emulator": emu_cmd})
    wall = time.perf_counter() - t0

    if not STOP.is_set() and any(code == EXIT_USAGE for code in codes.values()):
        return EXIT_USAGE, None  # the node printed its one-line error
    results = {name: _read_json(out / f"{name}.json") for name in ("emulator", "controller")}
    summary = summarise(emu_cfg, results, bus_cfg, wall, out)
    summary["exit_codes"] = codes
    if STOP.is_set():
        summary["interrupted"] = getattr(STOP, "reason", "interrupted")
    write_json(out / "summary.json", summary)
    if plot and summary.get("trace_available"):
        from .plots import plot_loops
        plot_loops(out / "emulator_trace.npz", summary, out / "loops.png")
    if STOP.is_set():
        print(f"{PROG}: interrupted ({summary['interrupted']}): nodes stopped, partial results in {out}/",
              file=sys.stderr)
        return EXIT_INTERRUPTED, summary
    failed = {n: c for n, c in codes.items() if c != EXIT_OK}
    if failed:
        print(f"{PROG}: error: " + ", ".join(f"{n} exited with {c}" for n, c in failed.items()), file=sys.stderr)
        return EXIT_FAULT, summary
    lock = summary.get("lock") or {}
    if emu_cfg["run.require_lock"] and not lock.get("locked", False):
        print(f"{PROG}: error: the loops did not hold lock: {lock.get('reason', 'no trace')}", file=sys.stderr)
        return EXIT_UNLOCKED, summary
    return EXIT_OK, summary


def log_path(out: Path, log: str) -> Path:
    """Where a run's bus log goes: a bare file name into the run's folder, a path as given."""
    return Path(log) if os.sep in log else out / log


class Checked:
    """The result of :func:`validate_runs`: resolved configurations per run, the nodes' bus options."""

    def __init__(self, emulator: dict[str, dict], controller: dict[str, dict], bus_args: list[str],
                 bus_cfg: dict[str, Any]):
        self.emulator, self.controller, self.bus_args, self.bus_cfg = emulator, controller, bus_args, bus_cfg


def start_controller_check(runs: dict[str, dict[str, Any]]) -> subprocess.Popen:
    """``hrg-controller --check-each`` on ``runs`` ({name: flat scenario}), started, not waited for."""
    ctl = subprocess.Popen([sys.executable, "-m", "hrg_controller.cli", "--check-each"], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ctl.stdin.write(json.dumps(runs))
        ctl.stdin.close()
    except OSError:  # it exited already: its stderr says why
        pass
    return ctl


def finish_controller_check(ctl: subprocess.Popen) -> dict[str, dict[str, Any]]:
    """The controller's resolved configurations per run, or its one error line as :class:`ScenarioError`."""
    reply, err = ctl.stdout.read(), ctl.stderr.read()  # stderr has a line only when stdout is empty
    ctl.wait()
    if ctl.returncode != EXIT_OK:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit code {ctl.returncode}"
        raise ScenarioError(f"controller: {last.split(': error: ', 1)[-1]}")
    try:
        return json.loads(reply)
    except ValueError:
        raise ScenarioError("controller: hrg-controller --check-each gave no JSON") from None


def validate_runs(runs: dict[str, dict[str, Any]], bus_ns: argparse.Namespace, dbc: str | None, out: Path,
                  log: str | None = None, run_dirs: bool = False) -> Checked:
    """The validation pass before any process starts, for one run (``{"": flat}``) or all of ``paper``'s.

    Checks every run's scenario on both sides (the emulator's keys here; the controller's by
    ``hrg-controller --check-each``, one subprocess for all runs, started first so that it runs while
    this process checks the rest: the harness imports nothing of hrg_controller), the DBC and its headroom
    for each run (:mod:`hrg_wire.headroom`, on both sides' values), the output folder, the bus log's format
    and place, and the bus options (:func:`hrg_wire.bus.check_bus_config`).  Nothing is written.  Every
    failure is one line (:class:`ScenarioError`, :class:`ContractError`, :class:`BusError`,
    :class:`OutputError`), naming the run when there are several.  ``run_dirs``: each run writes into
    ``out/NAME`` (paper), else into ``out``.
    """
    ctl = start_controller_check(runs)
    try:
        emu = scenario.resolve_each(resolve_emulator, runs)
        contract = Contract.load(dbc)
        preflight.check_output_dir(out, "--out")
        if log:
            first = next((n for n in runs if n), "")
            preflight.check_log(log_path(out / first if run_dirs and first else out, log))
        bus_args, bus_cfg = child_bus_args(bus_ns)
        controller = finish_controller_check(ctl)
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
    for name in runs:
        try:
            headroom.check(contract, {**emu[name], **controller.get(name, {})})
        except ContractError as exc:
            raise ContractError(f"{exc} (run {name})" if name else str(exc)) from None
    return Checked(emu, controller, bus_args, bus_cfg)


def supervise(commands: dict[str, list[str]]) -> dict[str, int]:
    """Start the processes, wait for all; when one fails, the others get CHILD_GRACE_S, then SIGTERM.

    When hrg-run is interrupted (SIGINT, SIGTERM, SIGHUP: :data:`STOP`), every node gets SIGTERM (it
    writes its results marked interrupted and exits) and, CHILD_GRACE_S later, SIGKILL: no orphans."""
    procs = {name: subprocess.Popen(cmd) for name, cmd in commands.items()}
    failed_at: float | None = None
    stopped_at: float | None = None
    while True:
        try:
            codes = [p.poll() for p in procs.values()]  # poll every process, every time
            if all(c is not None for c in codes):
                break
            now = time.monotonic()
            if STOP.is_set():
                if stopped_at is None:
                    stopped_at = now
                    _signal_all(procs, signal.SIGTERM)
                elif now - stopped_at > CHILD_GRACE_S:
                    _signal_all(procs, signal.SIGKILL)
            if failed_at is None and any(c not in (None, 0) for c in codes):
                failed_at = now
            if failed_at is not None and now - failed_at > CHILD_GRACE_S:
                _signal_all(procs, signal.SIGTERM)
                failed_at = math.inf
            time.sleep(0.05)
        except KeyboardInterrupt as exc:  # in the main thread: SIGINT, or SIGTERM/SIGHUP (raise_on_signals)
            STOP.reason = str(exc) or "SIGINT"
            STOP.set()
    return {name: p.returncode for name, p in procs.items()}


def _signal_all(procs: dict[str, subprocess.Popen], sig: int) -> None:
    for p in procs.values():
        if p.poll() is None:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def within(trace: dict[str, np.ndarray], E_cmd: float, Q_cmd: float, theta_cmd_deg: float | None) -> dict:
    """Per trace sample, whether E, Q, Li (and theta, where it is held: ``theta_cmd_deg`` not None) are within
    the convergence tolerances; by variable, and ``all``."""
    ok = {"E": np.abs(trace["E"] - E_cmd) <= E_REL_TOL * E_cmd, "Q": np.abs(trace["Q"] - Q_cmd) <= Q_ABS_TOL,
          "Li": np.abs(trace["Li"]) <= LI_ABS_TOL}
    if theta_cmd_deg is not None:
        ok["theta"] = np.abs(np.degrees(trace["theta"]) - theta_cmd_deg) <= THETA_TOL_DEG
    ok["all"] = np.logical_and.reduce(list(ok.values()))
    return ok


def settling(trace: dict[str, np.ndarray], E_cmd: float, Q_cmd: float, theta_cmd_deg: float | None) -> float | None:
    """First time after which E, Q, Li and theta (where held) all stay within the convergence tolerances to
    the end of the trace; None if they are not all within them at the end."""
    ok = within(trace, E_cmd, Q_cmd, theta_cmd_deg)["all"]
    if not len(ok) or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(trace["t"][bad[-1] + 1]) if len(bad) else float(trace["t"][0])


def lock_report(trace: dict[str, np.ndarray], cmd: dict[str, Any], emu: dict[str, Any], cfg: dict[str, Any]) -> dict:
    """The lock criterion of a run: over the last ``run.lock_window_s`` of the plant's trace, E, Q, Li (and
    theta, where it is held to the end) within the convergence tolerances at every sample; in real time
    also at most ``run.max_late_fraction`` of the cycles after the first answer without an answer by their
    tick (``missing``; a late answer's cycle is one of them)."""
    window = min(cfg["run.lock_window_s"], cfg["run.duration_s"])
    t = trace["t"]
    m = t >= (t[-1] - window) if len(t) else np.zeros(0, bool)
    ok = within(trace, cmd["E_cmd"], cmd["Q_cmd"], cmd["theta_cmd_deg"])
    checks: dict[str, Any] = {name: bool(np.all(v[m])) and bool(np.any(m)) for name, v in ok.items() if name != "all"}
    reasons = [f"{name} out of tolerance in the last {window:g} s" for name, good in checks.items() if not good]
    if cfg["run.mode"] == "realtime":
        f = emu.get("frames") or {}
        answered = max((emu.get("cycles") or 0) - f.get("startup_unanswered", 0), 1)
        share = f.get("missing", 0) / answered
        checks["late_missing_fraction"] = share
        if share > cfg["run.max_late_fraction"]:
            reasons.append(f"{100 * share:.1f} % of the cycles without an answer by their tick (limit "
                           f"{100 * cfg['run.max_late_fraction']:g} %)")
    return {"locked": not reasons, "window_s": window, "checks": checks, "reason": "; ".join(reasons) or None}


def summarise(emu_cfg: dict[str, Any], results: dict[str, Any], bus_cfg: dict[str, Any], wall: float,
              out: Path) -> dict[str, Any]:
    emu, ctl = results["emulator"] or {}, results["controller"] or {}
    ctl_cfg = ctl.get("config", {})
    summary: dict[str, Any] = {
        "config": {"scenario": {**emu_cfg, **ctl_cfg}, "bus": {k: v for k, v in bus_cfg.items()
                                                              if k != "can_filters"}},
        "cycles": emu.get("cycles"),
        "sim_s": emu.get("sim_s"),
        "wall_s": wall,
        "realtime_factor": (emu["sim_s"] / emu["wall_s"]) if emu.get("wall_s") else None,
        "frames": {"emulator": emu.get("frames"), "controller": ctl.get("frames")},
        "final": emu.get("final"),
        "controller_final": ctl.get("final"),
        "errors": {n: r.get("error") for n, r in (("emulator", emu), ("controller", ctl)) if r.get("error")},
        "trace_available": (out / "emulator_trace.npz").exists(),
    }
    if summary["trace_available"] and "controller.E_cmd" in ctl_cfg:
        tr = dict(np.load(out / "emulator_trace.npz"))
        held = ctl_cfg.get("controller.theta_hold") and \
            _as_float(ctl_cfg.get("controller.theta_hold_until_s", math.inf)) >= emu_cfg["run.duration_s"]
        cmd = {"E_cmd": ctl_cfg["controller.E_cmd"], "Q_cmd": ctl_cfg["controller.Q_cmd"],
               "theta_cmd_deg": ctl_cfg["controller.theta_cmd_deg"] if held else None}
        summary["commands"] = cmd
        settle = settling(tr, cmd["E_cmd"], cmd["Q_cmd"], cmd["theta_cmd_deg"])
        summary["settled_s"] = settle
        summary["converged"] = settle is not None
        summary["tolerances"] = {"E_rel": E_REL_TOL, "Q_abs": Q_ABS_TOL, "Li_abs": LI_ABS_TOL,
                                 "theta_deg": THETA_TOL_DEG}
        summary["lock"] = lock_report(tr, cmd, emu, emu_cfg)
    else:
        summary["lock"] = {"locked": False, "reason": "no trace (a node failed before the end of the run)"}
    return summary


def _as_float(v: Any) -> float:
    """A number from a node's results (strict JSON writes inf as "inf")."""
    return float(v) if isinstance(v, (int, float, str)) else math.nan


def _print_summary(s: dict[str, Any], out: Path) -> None:
    f = s.get("final") or {}
    lines = [f"{PROG}: {s.get('cycles')} cycles, {s.get('sim_s') or 0:.1f} s simulated in {s['wall_s']:.1f} s "
             f"({(s.get('realtime_factor') or 0):.2f}x real time)"]
    if f:
        lines.append(f"  final E={f['E']:.6f} Q={f['Q']:.6f} Li={f['Li']:.2e} theta={f['theta_deg']:.4f} deg "
                     f"dphi={f['dphi_deg']:.4f} deg")
    if "converged" in s:
        lines.append(f"  converged: {s['converged']}" + (f", settled after {s['settled_s']:.1f} s"
                                                         if s["converged"] else ""))
    lock = s.get("lock") or {}
    lines.append(f"  lock: {'held' if lock.get('locked') else 'LOST: ' + str(lock.get('reason'))}")
    for n, e in s["errors"].items():
        lines.append(f"  {n}: {e}")
    lines.append(f"  {out / 'summary.json'}" + (f", {out / 'loops.png'}" if s.get("trace_available") else ""))
    print("\n".join(lines), file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
