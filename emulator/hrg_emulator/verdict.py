"""The verdict on a closed-loop run: convergence, settling time and the lock criterion, from the plant's
trace, and the run's ``summary.json``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hrg_node.schedule import schedule_cycle

# Convergence criteria of the closed loop (issue "Closed loop over CAN"): E within 0.5 % of E_cmd,
# Q within 5e-4 of Q_cmd, |Li| below 1e-4, theta held within 0.1 deg of its command.
E_REL_TOL = 5e-3
Q_ABS_TOL = 5e-4
LI_ABS_TOL = 1e-4
THETA_TOL_DEG = 0.1


def within(trace: dict[str, np.ndarray], E_cmd: float, Q_cmd: float, theta_cmd_deg: float | None,
           hold_until_s: float = math.inf, excited_s: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Per trace sample, whether E, Q, Li (and theta, while it is held) are within the convergence tolerances.

    In ``excited_s`` the controller moves its quadrature command on purpose (the improved estimator's
    excitation): E, Q and theta are not judged there (nor at ``to``: the sample at the window's end still
    carries the excitation, the loops settle after it).

    :param trace: the plant's trace (``t``, ``E``, ``Q``, ``Li``, ``theta`` per sample)
    :param E_cmd: the energy command
    :param Q_cmd: the quadrature command
    :param theta_cmd_deg: the pattern angle command [deg], or None where theta is not held
    :param hold_until_s: simulated time at which the theta-hold is released [s]
    :param excited_s: [from, to] of the estimator's excitation of the quadrature command [s]
    :returns: boolean arrays by variable, and ``all``
    """
    t = trace["t"]
    free = (t >= excited_s[0]) & (t <= excited_s[1])
    ok = {"E": (np.abs(trace["E"] - E_cmd) <= E_REL_TOL * E_cmd) | free,
          "Q": (np.abs(trace["Q"] - Q_cmd) <= Q_ABS_TOL) | free, "Li": np.abs(trace["Li"]) <= LI_ABS_TOL}
    if theta_cmd_deg is not None:
        ok["theta"] = (np.abs(np.degrees(trace["theta"]) - theta_cmd_deg) <= THETA_TOL_DEG) | (t >= hold_until_s) | free
    ok["all"] = np.logical_and.reduce(list(ok.values()))
    return ok


def settling(trace: dict[str, np.ndarray], E_cmd: float, Q_cmd: float, theta_cmd_deg: float | None,
             hold_until_s: float = math.inf, excited_s: tuple[float, float] = (0.0, 0.0)) -> float | None:
    """First time after which E, Q, Li and theta (while held) all stay within the tolerances (:func:`within`).

    :param trace: the plant's trace (``t``, ``E``, ``Q``, ``Li``, ``theta`` per sample)
    :param E_cmd: the energy command
    :param Q_cmd: the quadrature command
    :param theta_cmd_deg: the pattern angle command [deg], or None where theta is not held
    :param hold_until_s: simulated time at which the theta-hold is released [s]
    :param excited_s: [from, to] of the estimator's excitation of the quadrature command [s]
    :returns: that time [s], or None if they are not all within them at the end of the trace
    """
    ok = within(trace, E_cmd, Q_cmd, theta_cmd_deg, hold_until_s, excited_s)["all"]
    if not len(ok) or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(trace["t"][bad[-1] + 1]) if len(bad) else float(trace["t"][0])


def lock_report(trace: dict[str, np.ndarray], cmd: dict[str, Any], emu: dict[str, Any], cfg: dict[str, Any]) -> dict:
    """The lock criterion of a run.

    Over the last ``run.lock_window_s`` of the plant's trace, E, Q, Li (and theta, while it is held; none of
    E, Q, theta in ``excited_s``) within the convergence tolerances at every sample; in real time also at most
    ``run.max_late_fraction`` of the cycles after the first answer without an answer by their tick
    (``missing``; a late answer's cycle is one of them).

    :param trace: the plant's trace
    :param cmd: ``E_cmd``, ``Q_cmd``, ``theta_cmd_deg`` and optionally ``theta_hold_until_s`` (default never
        released) and ``excited_s``
    :param emu: the emulator's results (its frame counts)
    :param cfg: the emulator's resolved keys (``run.*``)
    :returns: ``locked``, ``window_s``, ``checks`` per variable and ``reason`` (None when locked)
    """
    window = min(cfg["run.lock_window_s"], cfg["run.duration_s"])
    t = trace["t"]
    m = t >= (t[-1] - window) if len(t) else np.zeros(0, bool)
    ok = within(trace, cmd["E_cmd"], cmd["Q_cmd"], cmd["theta_cmd_deg"], cmd.get("theta_hold_until_s", math.inf),
                tuple(cmd.get("excited_s") or (0.0, 0.0)))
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
    """A run's summary: configuration, counts, the nodes' final values and the verdict (:func:`judge`).

    :param emu_cfg: the emulator's resolved keys
    :param results: the nodes' results, ``{"emulator": ..., "controller": ...}`` (None where a node wrote none)
    :param bus_cfg: the bus's configuration
    :param wall: the run's wall time [s]
    :param out: the run's folder (its ``emulator_trace.npz``)
    :returns: the summary, as ``summary.json`` holds it
    """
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
        "latency": emu.get("latency"),
        "final": emu.get("final"),
        "controller_final": ctl.get("final"),
        "errors": {n: r.get("error") for n, r in (("emulator", emu), ("controller", ctl)) if r.get("error")},
        "trace_available": (out / "emulator_trace.npz").exists(),
    }
    trace = dict(np.load(out / "emulator_trace.npz")) if summary["trace_available"] else None
    summary.update(judge(emu_cfg, ctl_cfg, emu, trace))
    return summary


def judge(emu_cfg: dict[str, Any], ctl_cfg: dict[str, Any], emu: dict[str, Any],
          trace: dict[str, np.ndarray] | None) -> dict[str, Any]:
    """The verdict on a run, from the plant's trace judged against the controller's resolved keys.

    :param emu_cfg: the emulator's resolved keys
    :param ctl_cfg: the controller's resolved keys (its results' ``config``, or the scenario's set-points as
        :func:`hrg_node.setpoints.resolve_setpoints` gives them)
    :param emu: the emulator's results
    :param trace: the plant's trace, or None (no trace)
    :returns: ``commands``, ``settled_s``, ``converged``, ``tolerances`` and ``lock`` (only ``lock`` without a trace)
    """
    if trace is None or "controller.E_cmd" not in ctl_cfg:
        return {"lock": {"locked": False, "reason": "no trace (a node failed before the end of the run)"}}
    # the theta-hold's command counts while the hold is on: until the cycle the controller releases it
    # (hrg_node.schedule.schedule_cycle), in simulated time
    hz = emu_cfg["run.cycle_hz"]
    release = schedule_cycle(_as_float(ctl_cfg.get("controller.startup_s", 0.0)),
                             _as_float(ctl_cfg.get("controller.theta_hold_until_s", math.inf)), hz) / hz
    held = bool(ctl_cfg.get("controller.theta_hold")) and release > 0.0
    # the improved estimator's excitation moves Q (and with it E, theta) off their commands on purpose
    excited = None
    if ctl_cfg.get("controller.estimator") == "improved":
        a, b = (_as_float(x) for x in ctl_cfg.get("controller.improved_window_s", (0.0, 0.0)))
        excited = [schedule_cycle(_as_float(ctl_cfg.get("controller.startup_s", 0.0)), x, hz) / hz for x in (a, b)]
    cmd = {"E_cmd": ctl_cfg["controller.E_cmd"], "Q_cmd": ctl_cfg["controller.Q_cmd"],
           "theta_cmd_deg": ctl_cfg["controller.theta_cmd_deg"] if held else None,
           "theta_hold_until_s": release if held else None, "excited_s": excited}
    hold_until = release if held else math.inf
    settle = settling(trace, cmd["E_cmd"], cmd["Q_cmd"], cmd["theta_cmd_deg"], hold_until,
                      tuple(excited or (0.0, 0.0)))
    lock = lock_report(trace, {**cmd, "theta_hold_until_s": hold_until}, emu, emu_cfg)
    want = int(round(emu_cfg["run.duration_s"] * hz))
    if (emu.get("cycles") or 0) < want:  # a run cut short (a failed firmware, an interrupt) never held lock
        short = f"the run ended after {emu.get('cycles') or 0} of its {want} cycles"
        lock.update(locked=False, reason="; ".join(r for r in (short, lock["reason"]) if r))
    return {"commands": cmd, "settled_s": settle, "converged": settle is not None,
            "tolerances": {"E_rel": E_REL_TOL, "Q_abs": Q_ABS_TOL, "Li_abs": LI_ABS_TOL, "theta_deg": THETA_TOL_DEG},
            "lock": lock}


def _as_float(v: Any) -> float:
    """A number from a node's results (strict JSON writes inf as "inf")."""
    return float(v) if isinstance(v, (int, float, str)) else math.nan

