"""The robustness table of issue 13 ("Fidelity for real gyros"): the improved estimator and compensation on
gyros whose mean damping and frequency the controller does not know, on both plant models.

    scripts/robustness                    # every row, both models, Q_cmd 0.01 and 0 (~30 min on 2 cores)
    scripts/robustness --rows table1,q2e4 --models averaged --readme ''   # a part, no README update

Per row (a plant: Q-factor, NCO offset, split, axes; the controller's model stays at Table 1, Q-factor 1e5),
plant model and Q_cmd, the runs of ``hrg-run paper``'s improved mode:

- estimation: the start-up stage (30 s at 10x the loop gains, x the split in Hz above 1 Hz: :func:`startup_gain`,
  from a cold start at theta0 = 0), then the
  joint estimator (hrg_controller.observer) over 10-120 s with its excitation of the quadrature command;
  its final estimate of omega_c, omega_s, tau_c, tau_s, the mean damping 1/tau and the NCO offset against
  the plant's truth;
- drift: for theta0 = 0, 10, ..., 80 deg, the start-up stage at theta0, then 60 s with the theta-hold
  released and the improved compensation on with that estimate: the plant's theta rate over those 60 s (a
  line fitted to its trace) [deg/h].

Goal (issue 13): every imperfection within 1 % and the drift at most 0.01 deg/h.

Each run is the in-process fast path (:mod:`.inprocess`: the gyro core of ``plant.model`` and the reference
controller's core called in turn, the values at the DBC's resolution): the same numbers as a lock-step run
of the two processes over the bus, ~10x faster.  ``--jobs`` runs the (row, model, Q_cmd) sets in parallel
processes.  The table goes into README.md between the markers below.  Like :mod:`.inprocess` a harness-level
tool (it holds both sides), never part of either node.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hrg_controller.config import controller_params, resolve_controller
from hrg_emulator.config import plant_params, resolve_emulator
from hrg_node.cli import write_json
from hrg_node import table1
from hrg_node.scenario import ESTIMATE_KEYS

from . import inprocess
from .readme import README, write_between
from .staging import STARTUP_GAIN, STARTUP_S, estimates_keys

BEGIN, END = "<!-- robustness table: begin (scripts/robustness writes it) -->", "<!-- robustness table: end -->"

ESTIMATION_S = 120.0          # the improved estimator's window ends here (controller.improved_window_s)
DRIFT_S = 60.0                # as section 5.2 of the paper (hrg-run paper's drift runs)
THETA0_DEG = tuple(range(0, 90, 10))
Q_CMDS = (0.01, 0.0)
MODELS = ("averaged", "carrier")
DEG_H = math.degrees(1.0) * 3600.0  # (rad/s) -> (deg/h)
GOAL_REL = 0.01               # issue 13: every imperfection within 1 %
GOAL_DEG_H = 0.01             # ... and the compensated drift at most 0.01 deg/h
TRACE_EVERY = 10              # cycles between trace samples of a run (200 Hz at 2 kHz, as hrg-run's trace)



def nco_offset(hz: float) -> dict[str, float]:
    """An NCO offset of ``hz`` [Hz] the controller does not know: the resonator that far below the NCO's nominal
    frequency, which stays Table 1's, the controller model's omega (the firmware knows its own reference; the
    forcer's gain is the resonator's: docs/equations.md, section 6.1)."""
    return {"plant.omega_hz": table1.OMEGA_HZ - hz, "electronics.nco_offset_hz": hz}


# The rows: the plant's keys (the controller's model stays at Table 1: controller.model.q_factor = 1e5,
# omega 7412 Hz), the ranges at their ends, and all of them at once.
ROWS: dict[str, tuple[str, dict[str, Any]]] = {
    "table1": ("Table 1", {}),
    "q2e4": ("Q-factor 2e4", {"plant.q_factor": 2e4}),
    "q1e6": ("Q-factor 1e6", {"plant.q_factor": 1e6}),
    "nco+10": ("NCO offset +10 mHz", nco_offset(0.01)),
    "nco-10": ("NCO offset -10 mHz", nco_offset(-0.01)),
    "split0.1": ("split 0.1 Hz", {"plant.split_hz": 0.1}),
    "split3": ("split 3 Hz", {"plant.split_hz": 3.0}),
    "axes": ("θω 30°, θτ −40°", {"plant.theta_omega_deg": 30.0, "plant.theta_tau_deg": -40.0}),
    "all": ("all at once: Q 2e4, +10 mHz, 3 Hz, θω 20°, θτ −35°",
            {"plant.q_factor": 2e4, **nco_offset(0.01), "plant.split_hz": 3.0,
             "plant.theta_omega_deg": 20.0, "plant.theta_tau_deg": -35.0}),
}


def startup_gain(plant: dict[str, Any]) -> float:
    """The start-up stage's gain: ``hrg-run paper``'s 10x for Table 1's 1 Hz split, times the split in Hz above it.

    The quadrature loop must outrun the split's quadrature drive, Q' ~ split sqrt(E^2 - Q^2): at 3 Hz,
    theta0 = 50 deg and Q_cmd = 0, 10x lets |Q| reach E within 0.18 s of the cold start and the loops are
    lost (2017 deg/h); 30x holds them (drift 8e-7 deg/h with the true parameters).

    :param plant: the row's plant keys
    :returns: the gain
    """
    return STARTUP_GAIN * max(1.0, float(plant.get("plant.split_hz", 1.0)))


def estimation_keys(plant: dict[str, Any], model: str, Q_cmd: float, estimation_s: float = ESTIMATION_S
                    ) -> dict[str, Any]:
    """The scenario keys of a row's estimation run: the start-up stage, then the improved estimator.

    :param plant: the row's plant keys
    :param model: the plant model, "averaged" or "carrier"
    :param Q_cmd: the quadrature command
    :param estimation_s: where the estimator's window ends [s]
    :returns: the flat keys
    """
    return {**plant, "plant.model": model, "controller.Q_cmd": Q_cmd, "controller.startup_s": STARTUP_S,
            "controller.startup_gain": startup_gain(plant), "controller.estimator": "improved",
            "controller.improved_window_s": [10.0, estimation_s], "run.duration_s": STARTUP_S + estimation_s}


def drift_keys(plant: dict[str, Any], model: str, Q_cmd: float, theta0: float, est: dict[str, float],
               drift_s: float = DRIFT_S) -> dict[str, Any]:
    """The scenario keys of a row's drift run: the start-up stage at theta0, then the hold released.

    :param plant: the row's plant keys
    :param model: the plant model
    :param Q_cmd: the quadrature command
    :param theta0: the initial and commanded pattern angle [deg]
    :param est: the estimate the compensation uses
    :param drift_s: the drift window [s]
    :returns: the flat keys
    """
    return {**plant, "plant.model": model, "controller.Q_cmd": Q_cmd, "controller.startup_s": STARTUP_S,
            "controller.startup_gain": startup_gain(plant), "plant.initial.theta_deg": float(theta0),
            "controller.theta_cmd_deg": float(theta0), "controller.theta_hold_until_s": 0.0,
            "controller.compensation": "improved", "run.duration_s": STARTUP_S + drift_s, **estimates_keys(est)}


def closed_loop(flat: dict[str, Any], drift_s: tuple[float, float] | None = None) -> dict[str, Any]:
    """One in-process run (:func:`.inprocess.run`): the controller's final estimate and 1/tau.

    With ``drift_s`` also the plant's pattern-angle rate over that window: the least-squares slope of its
    trace (200 Hz).  (Not the end points' difference, as ``hrg-run paper`` takes: the carrier model's truth is
    the osculating amplitudes at the cycle boundary, whose 2 phi ripple moves theta by ~2e-7 rad from one
    sample to the next, 0.0007 deg/h over 60 s.)

    :param flat: the run's scenario keys
    :param drift_s: (from, to) [s], or None
    :returns: ``estimates`` (ESTIMATE_KEYS), ``inv_tau`` and, with ``drift_s``, ``drift_deg_per_h``
    """
    r = inprocess.run(flat, every=TRACE_EVERY)
    e = r.emulator
    wc, ws, tc, ts, d, n = r.state.p_hat
    model = controller_params(resolve_controller(flat)).model
    out: dict[str, Any] = {"estimates": dict(zip(ESTIMATE_KEYS, (wc, ws, tc, ts, d, n / (2 * math.pi)))),
                           "inv_tau": model.inv_tau + d}
    if drift_s is not None:
        m = (e["t"] >= drift_s[0]) & (e["t"] <= drift_s[1])
        out["drift_deg_per_h"] = float(np.polyfit(e["t"][m], e["theta"][m], 1)[0]) * DEG_H
    return out


def truth(plant: dict[str, Any]) -> dict[str, float]:
    """A row's true imperfections, as the emulator builds its plant.

    :param plant: the row's plant keys
    :returns: omega_c, omega_s, tau_c, tau_s, inv_tau and nco_offset_hz
    """
    cfg = resolve_emulator(plant)
    p = plant_params(cfg)
    return {"omega_c": p.omega_c, "omega_s": p.omega_s, "tau_c": p.tau_c, "tau_s": p.tau_s, "inv_tau": p.inv_tau,
            "nco_offset_hz": cfg["electronics.nco_offset_hz"]}


def evaluate(row: str, model: str, Q_cmd: float, thetas: tuple[float, ...] = THETA0_DEG,
             estimation_s: float = ESTIMATION_S, drift_s: float = DRIFT_S) -> dict[str, Any]:
    """One (row, plant model, Q_cmd): the estimation run, its errors, and the drift runs over the angles.

    :param row: the row's name (:data:`ROWS`)
    :param model: the plant model
    :param Q_cmd: the quadrature command
    :param thetas: the drift runs' theta0 [deg]
    :param estimation_s: where the estimator's window ends [s]
    :param drift_s: the drift window [s]
    :returns: the row's result: truth, estimates, errors, drifts, the worst, whether within the goal
    """
    t0 = time.perf_counter()
    plant = ROWS[row][1]
    tr = truth(plant)
    run = closed_loop(estimation_keys(plant, model, Q_cmd, estimation_s))
    est = run["estimates"]
    rel = {k: (est[k] - tr[k]) / abs(tr[k]) for k in ESTIMATE_KEYS[:4]}
    drifts = [closed_loop(drift_keys(plant, model, Q_cmd, th, est, drift_s),
                          (STARTUP_S, STARTUP_S + drift_s))["drift_deg_per_h"] for th in thetas]
    worst = int(np.argmax(np.abs(drifts)))
    return {"row": row, "model": model, "Q_cmd": Q_cmd, "truth": tr, "estimates": est,
            "relative_error": rel, "max_relative_error": max(abs(x) for x in rel.values()),
            "inv_tau_relative_error": (run["inv_tau"] - tr["inv_tau"]) / tr["inv_tau"],
            "nco_offset_error_hz": est["nco_offset_hz"] - tr["nco_offset_hz"],
            "theta0_deg": list(thetas), "drift_deg_per_h": drifts, "worst_drift_deg_per_h": abs(drifts[worst]),
            "worst_theta0_deg": thetas[worst],
            "within_goal": max(abs(x) for x in rel.values()) <= GOAL_REL and abs(drifts[worst]) <= GOAL_DEG_H,
            "wall_s": time.perf_counter() - t0}


def table_markdown(results: list[dict[str, Any]]) -> str:
    """The robustness table.

    :param results: :func:`evaluate`'s results, in order
    :returns: a markdown table
    """
    lines = ["| row | plant model | Q_cmd | ωc | ωs | τc | τs | 1/τ | NCO offset | worst drift over θ0 = 0…80° | goal |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        e = r["relative_error"]
        lines.append(
            f"| {ROWS[r['row']][0]} | {r['model']} | {r['Q_cmd']:g} | "
            + " | ".join(f"{100 * e[k]:+.4f} %" for k in ESTIMATE_KEYS[:4])
            + f" | {100 * r['inv_tau_relative_error']:+.4f} % | {1e6 * r['nco_offset_error_hz']:+.2f} µHz | "
            f"{r['worst_drift_deg_per_h']:.4f} °/h (θ0 = {r['worst_theta0_deg']}°) | "
            f"{'yes' if r['within_goal'] else '**no**'} |")
    return "\n".join(lines)


def write_readme(path: Path, table: str) -> None:
    """Put the table between the robustness markers of a README.

    :param path: the README
    :param table: the markdown table (:func:`table_markdown`)
    :raises SystemExit: if ``path`` does not have the markers
    """
    try:
        write_between(path, BEGIN, END, table)
    except ValueError:
        raise SystemExit(f"scripts/robustness: error: {path} has no robustness table markers ({BEGIN})") from None


def _one(args: tuple[str, str, float]) -> dict[str, Any]:
    return evaluate(*args)


def main(argv: list[str] | None = None) -> int:
    """``scripts/robustness``: the rows run, the table printed and written into the README.

    :param argv: the arguments (default ``sys.argv[1:]``)
    :returns: the exit code: 0, 2 for bad arguments
    """
    ap = argparse.ArgumentParser(prog="scripts/robustness", description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default=",".join(ROWS), help=f"rows, comma separated (default all: {','.join(ROWS)})")
    ap.add_argument("--models", default=",".join(MODELS), help="plant models (default averaged,carrier)")
    ap.add_argument("--q-cmd", default=",".join(f"{q:g}" for q in Q_CMDS), help="Q_cmd values (default 0.01,0)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes (default 2)")
    ap.add_argument("--json", default="out/robustness.json", help="results (default out/robustness.json)")
    ap.add_argument("--readme", default=str(README), help="README to write the table into ('' for none)")
    a = ap.parse_args(argv)
    rows, models = a.rows.split(","), a.models.split(",")
    bad = [r for r in rows if r not in ROWS] + [m for m in models if m not in MODELS]
    try:
        qs = [float(q) for q in a.q_cmd.split(",")]
    except ValueError:
        bad.append(a.q_cmd)
    if bad or a.jobs < 1:
        print(f"scripts/robustness: error: unknown {', '.join(bad) or f'--jobs {a.jobs}'}", file=sys.stderr)
        return 2
    todo = [(r, m, q) for r in rows for m in models for q in qs]
    t0 = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for res in pool.map(_one, todo):
            results.append(res)
            print(f"scripts/robustness: {ROWS[res['row']][0]:50s} {res['model']:8s} Q_cmd {res['Q_cmd']:<5g} "
                  f"max error {100 * res['max_relative_error']:.4f} %, worst drift {res['worst_drift_deg_per_h']:.4f} "
                  f"deg/h at {res['worst_theta0_deg']} deg ({res['wall_s']:.0f} s; {time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    write_json(Path(a.json), {"results": results, "wall_s": time.perf_counter() - t0})
    table = table_markdown(results)
    print(table)
    if a.readme:
        write_readme(Path(a.readme), table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
