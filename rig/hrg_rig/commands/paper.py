"""``hrg-run paper``: every simulation of section 5 of Pi & Bang (2013), over the bus, and beyond.

Each run is a two-process closed loop (:func:`hrg_rig.pair.run_pair`) on a bus of its own, logged.  Every run
starts with the start-up stage the paper leaves out of its figures: PI loops and theta-hold from a cold
start at theta0 until settled (``STARTUP_S``); the figures' t = 0 is its end.  With Table-1 gains a cold
start takes ~72 s at theta0 = 0 and does not acquire at all where the split's quadrature drive is large
(theta0 near theta_omega + 45 deg: measured at 40 deg, the pattern runs away), so the start-up stage runs
the amplitude, quadrature and theta-hold loops at ``STARTUP_GAIN`` times the Table-1 gains and hands over
bumplessly to Table 1 at t = 0.

Runs
  observer          stages of section 5.1: 0-10 s PI only, 10-50 s omega observer, 50-120 s tau observer
                    with omega_hat frozen (Figs. 2-4); E_cmd > Q_cmd > 0
  fig5              the tau observer with the exact omega (the one place the controller is given truth)
  fig6              the omega observer with Q_cmd = 0: no persistent excitation (eq. 14)
  improved          the joint estimator (:mod:`hrg_controller.observer`) in the same 120 s
  drift_*           section 5.2: theta-hold released at t = 0, Omega = 0, 60 s; without compensation, with
                    the paper's estimates (eq. 19), with the improved estimates (exact FL); for
                    theta0 = 0, 10, ..., 80 deg at the estimation operating point, and in conventional
                    operation (Q_cmd = 0) for theta0 = 0, 20, ..., 80 deg
  rotation          improved compensation, Q_cmd = 0, under an input-rate profile: the angle readout
                    -theta/k against the input angle
The estimates are handed from the observer runs to the drift runs as scenario keys.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from hrg_emulator.config import plant_params, resolve_emulator
from hrg_node import signals
from hrg_node.bus import add_bus_arguments
from hrg_node.cli import (EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNLOCKED, add_scenario_arguments,
                          scenario_from_namespace, write_json)
from hrg_node.scenario import ESTIMATE_KEYS

from ..pair import PROG, exclusive, run_pair, validate_runs
from ..staging import STARTUP_GAIN, STARTUP_S, estimates_keys

OBSERVER_S = 120.0      # section 5.1
DRIFT_S = 60.0          # section 5.2: drift |theta(60 s) - theta0| / 60 s
THETA0_DEG = tuple(range(0, 90, 10))
CONVENTIONAL_THETA0_DEG = (0, 20, 40, 60, 80)
DEG_H = math.degrees(1.0) * 3600.0  # (rad/s) -> (deg/h)
ROTATION_PROFILE = [[0.0, 0.0], [10.0, 0.0], [20.0, 20.0], [35.0, 20.0], [45.0, -10.0], [60.0, -10.0]]  # [s, deg/s]
PARAMS = ESTIMATE_KEYS[:4]  # the imperfections of eq. 4


def plan_first(truth: dict[str, float], Q_cmd: float) -> dict[str, dict[str, Any]]:
    s = {"controller.startup_s": STARTUP_S, "controller.startup_gain": STARTUP_GAIN}
    runs = {
        "observer": {**s, "controller.estimator": "paper", "run.duration_s": STARTUP_S + OBSERVER_S},
        "fig5": {**s, "controller.estimator": "paper", "controller.omega_observer_s": [0.0, 0.0],
                 **estimates_keys({**truth, "tau_c": 0.0, "tau_s": 0.0}), "run.duration_s": STARTUP_S + OBSERVER_S},
        "fig6": {**s, "controller.estimator": "paper", "controller.Q_cmd": 0.0,
                 "controller.allow_no_excitation": True, "controller.tau_observer_s": [0.0, 0.0],
                 "run.duration_s": STARTUP_S + 50.0},
        "improved": {**s, "controller.estimator": "improved", "run.duration_s": STARTUP_S + OBSERVER_S},
    }
    for th in THETA0_DEG:
        runs[f"drift_off_{th}"] = drift_run(th, Q_cmd, "off", None)
    for th in CONVENTIONAL_THETA0_DEG:
        runs[f"conv_off_{th}"] = drift_run(th, 0.0, "off", None)
    return runs


def plan_second(paper_est: dict, improved_est: dict, Q_cmd: float) -> dict[str, dict[str, Any]]:
    runs = {}
    for th in THETA0_DEG:
        runs[f"drift_paper_{th}"] = drift_run(th, Q_cmd, "paper", paper_est)
        runs[f"drift_improved_{th}"] = drift_run(th, Q_cmd, "improved", improved_est)
    for th in CONVENTIONAL_THETA0_DEG:
        runs[f"conv_paper_{th}"] = drift_run(th, 0.0, "paper", paper_est)
        runs[f"conv_improved_{th}"] = drift_run(th, 0.0, "improved", improved_est)
    runs["rotation"] = {**drift_run(0, 0.0, "improved", improved_est),
                        "plant.rate_profile": [[STARTUP_S + t, r] for t, r in ROTATION_PROFILE]}
    return runs


def drift_run(theta0: float, Q_cmd: float, comp: str, est: dict | None) -> dict[str, Any]:
    run = {"controller.startup_s": STARTUP_S, "controller.startup_gain": STARTUP_GAIN,
           "plant.initial.theta_deg": float(theta0),
           "controller.theta_cmd_deg": float(theta0), "controller.Q_cmd": Q_cmd,
           "controller.theta_hold_until_s": 0.0, "controller.compensation": comp,
           "run.duration_s": STARTUP_S + DRIFT_S}
    if est is not None:
        run.update(estimates_keys(est))
    return run


def add_parser(sub) -> None:
    p = sub.add_parser("paper", help="reproduce section 5 of the paper (all runs over the bus)",
                       description="Run every simulation of section 5 of Pi & Bang (2013) with emulator and "
                       "controller as separate processes, and the improved estimator beside it.")
    p.add_argument("--out", default="out/paper", metavar="DIR", help="output folder (default: out/paper)")
    add_scenario_arguments(p, scenario="base scenario (default: Table 1)",
                           overrides="override a base scenario key (repeatable)", dbc=None)
    p.add_argument("--jobs", type=int, default=2, metavar="N", help="runs in parallel (default 2: one per core)")
    p.add_argument("--log", default="bus.blf", metavar="NAME", help="bus log file name per run (default bus.blf)")
    add_bus_arguments(p)
    p.set_defaults(run=run_paper)


def run_paper(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        print(f"{PROG}: error: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    base = scenario_from_namespace(args)
    cfg = resolve_emulator(base)
    pp = plant_params(cfg)
    truth = {"omega_c": pp.omega_c, "omega_s": pp.omega_s, "tau_c": pp.tau_c, "tau_s": pp.tau_s}
    out = Path(args.out)
    # Every run's scenario, both sides, before the first starts: the second plan's estimates are not known
    # yet, so the truth stands in for them (same keys, values of the same size).  The base's Q_cmd is taken
    # as given when it is a number; it is checked with the rest.
    q = base.get("controller.Q_cmd", 0.01)
    Q_cmd = float(q) if isinstance(q, (int, float)) and not isinstance(q, bool) else 0.01
    every = {"": base, **{n: {**base, **r} for n, r in {**plan_first(truth, Q_cmd),
                                                         **plan_second(truth, truth, Q_cmd)}.items()}}
    checked = validate_runs(every, args, None, out=out, log=args.log, run_dirs=True)
    Q_cmd = checked.controller[""]["controller.Q_cmd"]
    with exclusive(out):  # one hrg-run paper per folder; each run below holds its own folder too
        return _run_all(args, base, truth, Q_cmd, out)


def _run_all(args, base, truth, Q_cmd, out: Path) -> int:
    t0 = time.perf_counter()
    done: dict[str, dict] = {}
    first = plan_first(truth, Q_cmd)
    total = len(first) + 2 * len(THETA0_DEG) + 2 * len(CONVENTIONAL_THETA0_DEG) + 1
    code = _execute(first, base, out, args, done, t0, total)
    if code != EXIT_OK:
        return code
    paper_est = final_estimates(out / "observer")
    improved_est = final_estimates(out / "improved")
    code = _execute(plan_second(paper_est, improved_est, Q_cmd), base, out, args, done, t0, total)
    if code != EXIT_OK:
        return code
    summary = summarise(out, truth, done, time.perf_counter() - t0)
    write_json(out / "summary.json", summary)
    from ..plots import paper_figures
    paper_figures(out, summary)
    print(format_summary(summary, out), file=sys.stderr)
    return EXIT_OK


def _execute(runs: dict[str, dict], base: dict, out: Path, args, done: dict, t0: float, total: int) -> int:
    def one(name: str):
        flat = {**base, **runs[name]}
        code, summary = run_pair(flat, out / name, args, log=args.log, quiet=True, plot=False)
        return name, code, summary

    failures = []
    pool = ThreadPoolExecutor(max_workers=args.jobs)
    pending = {pool.submit(one, name) for name in runs}
    try:
        while pending:
            # a bounded wait: a signal another thread took is acted on within it
            finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in finished:
                name, code, summary = fut.result()
                done[name] = summary or {}
                # a run whose loops lost lock (exit 4) is a result here (e.g. eq. 19 running away), not a failure
                status = {EXIT_OK: "ok", EXIT_UNLOCKED: "ok, lock lost"}.get(code, f"FAILED (exit {code})")
                rt = (summary or {}).get("realtime_factor") or 0.0
                print(f"{PROG} paper: [{len(done):2d}/{total}] {name:20s} {status}, "
                      f"{(summary or {}).get('sim_s') or 0:6.1f} s simulated in "
                      f"{(summary or {}).get('wall_s', 0):5.1f} s ({rt:.2f}x), {time.perf_counter() - t0:6.0f} s "
                      f"elapsed", file=sys.stderr, flush=True)
                if code not in (EXIT_OK, EXIT_UNLOCKED):
                    failures.append(name)
    except KeyboardInterrupt:  # SIGINT, SIGTERM, SIGHUP (signals.reason()): the runs under way stop their nodes
        with signals.deferred():
            pool.shutdown(wait=True, cancel_futures=True)
            print(f"{PROG} paper: interrupted ({signals.reason()}); finished runs are in {out}/", file=sys.stderr)
        return EXIT_INTERRUPTED
    pool.shutdown()
    return EXIT_FAULT if failures else EXIT_OK


def _trace(run_dir: Path, node: str) -> dict[str, np.ndarray]:
    return dict(np.load(run_dir / f"{node}_trace.npz"))


def _at(tr: dict[str, np.ndarray], key: str, t: float) -> float:
    i = int(np.argmin(np.abs(tr["t"] - t)))
    return float(tr[key][i])


def final_estimates(run_dir: Path) -> dict[str, float]:
    """The controller's estimates at the end of a run (``controller.json``), as ESTIMATE_KEYS."""
    est = json.loads((run_dir / "controller.json").read_text())["estimates"]
    return {k: float(est[k]) for k in ESTIMATE_KEYS}


def drift_deg_h(run_dir: Path) -> float:
    """|theta(t0 + 60 s) - theta(t0)| / 60 s of the plant [deg/h], t0 the end of the start-up stage."""
    tr = _trace(run_dir, "emulator")
    return abs(_at(tr, "theta", STARTUP_S + DRIFT_S) - _at(tr, "theta", STARTUP_S)) / DRIFT_S * DEG_H


def fig6_error_growth(run_dir: Path, truth: dict[str, float]) -> dict[str, float]:
    """Fig. 6: how the omega observer's error grows without excitation, from its start to its end.

    :param run_dir: the ``fig6`` run's folder (its ``controller_trace.npz``)
    :param truth: the plant's ``omega_c``, ``omega_s`` [rad/s]
    :returns: ``initial_error_norm`` and ``final_error_norm``, the norm of omega - omega_hat [rad/s] 10 s and
        50 s after the start-up stage, and ``omega_hat_error_growth``, their ratio
    """
    f6 = _trace(run_dir, "controller")
    w_true = np.array([truth["omega_c"], truth["omega_s"]])
    e0 = np.linalg.norm(w_true - [_at(f6, "omega_c", STARTUP_S + 10.0), _at(f6, "omega_s", STARTUP_S + 10.0)])
    e1 = np.linalg.norm(w_true - [_at(f6, "omega_c", STARTUP_S + 50.0), _at(f6, "omega_s", STARTUP_S + 50.0)])
    return {"omega_hat_error_growth": float(e1 / e0), "initial_error_norm": float(e0), "final_error_norm": float(e1)}


def _sweep(out: Path, prefix: str, thetas) -> dict[str, Any]:
    vals = [drift_deg_h(out / f"{prefix}_{th}") for th in thetas]
    return {"theta0_deg": list(thetas), "deg_per_h": vals, "worst_deg_per_h": max(vals),
            "worst_theta0_deg": thetas[int(np.argmax(vals))]}


def summarise(out: Path, truth: dict[str, float], done: dict[str, dict], wall: float) -> dict[str, Any]:
    obs = _trace(out / "observer", "controller")
    t2, t3 = STARTUP_S + 50.0, STARTUP_S + OBSERVER_S
    w_end = np.array([_at(obs, "omega_c", t2), _at(obs, "omega_s", t2)])
    m = (obs["t"] >= STARTUP_S + 10.0) & (obs["t"] <= t2)
    dev = np.hypot(obs["omega_c"][m] - w_end[0], obs["omega_s"][m] - w_end[1])
    out_of_band = np.flatnonzero(dev > 0.01 * np.linalg.norm(w_end))
    settle = float(obs["t"][m][out_of_band[-1] + 1] - (STARTUP_S + 10.0)) if len(out_of_band) else 0.0
    f5 = _trace(out / "fig5", "controller")
    imp = final_estimates(out / "improved")
    sweep_off = _sweep(out, "drift_off", THETA0_DEG)
    sweep_paper = _sweep(out, "drift_paper", THETA0_DEG)
    sweep_imp = _sweep(out, "drift_improved", THETA0_DEG)
    conv_off = _sweep(out, "conv_off", CONVENTIONAL_THETA0_DEG)
    conv_imp = _sweep(out, "conv_improved", CONVENTIONAL_THETA0_DEG)
    conv_paper = _sweep(out, "conv_paper", CONVENTIONAL_THETA0_DEG)
    rot_e = _trace(out / "rotation", "emulator")
    rot_c = _trace(out / "rotation", "controller")
    m = rot_c["t"] >= STARTUP_S
    readout = np.degrees(rot_c["angle"][m] - rot_c["angle"][m][0])
    truth_angle = np.degrees(np.interp(rot_c["t"][m], rot_e["t"], rot_e["input_angle"])
                             - np.interp(STARTUP_S, rot_e["t"], rot_e["input_angle"]))
    return {
        "truth": truth,
        "startup_s": STARTUP_S,
        "observer": {"omega_hat_end_stage2": w_end.tolist(),
                     "tau_hat_end_stage3": [_at(obs, "tau_c", t3), _at(obs, "tau_s", t3)],
                     "omega_settle_s": settle,
                     "omega_settle_definition": "time after the stage-2 start after which omega_hat stays within "
                                                "1 % (of its norm) of its end-of-stage-2 value"},
        "fig5": {"tau_hat_end": [_at(f5, "tau_c", t3), _at(f5, "tau_s", t3)]},
        "fig6": fig6_error_growth(out / "fig6", truth),
        "drift": {"uncompensated_deg_per_h": sweep_off["deg_per_h"][0],
                  "compensated_deg_per_h": sweep_paper["deg_per_h"][0],
                  "reduction": sweep_off["deg_per_h"][0] / max(sweep_paper["deg_per_h"][0], 1e-300)},
        "drift_sweep": {"theta0_deg": list(THETA0_DEG), "uncompensated_deg_per_h": sweep_off["deg_per_h"],
                        "compensated_deg_per_h": sweep_paper["deg_per_h"],
                        "worst_uncompensated_deg_per_h": sweep_off["worst_deg_per_h"],
                        "worst_compensated_deg_per_h": sweep_paper["worst_deg_per_h"],
                        "worst_compensated_theta0_deg": sweep_paper["worst_theta0_deg"]},
        "drift_conventional": {"Q_cmd": 0.0, "theta0_deg": list(CONVENTIONAL_THETA0_DEG),
                               "uncompensated_deg_per_h": conv_off["deg_per_h"],
                               "compensated_deg_per_h": conv_paper["deg_per_h"],
                               "worst_uncompensated_deg_per_h": conv_off["worst_deg_per_h"],
                               "worst_compensated_deg_per_h": conv_paper["worst_deg_per_h"]},
        "improved": {
            **imp,
            "relative_error": {k: abs(imp[k] - truth[k]) / abs(truth[k]) for k in PARAMS},
            "drift": {"uncompensated_deg_per_h": sweep_off["deg_per_h"][0],
                      "compensated_deg_per_h": sweep_imp["deg_per_h"][0]},
            "drift_sweep": {"theta0_deg": list(THETA0_DEG), "uncompensated_deg_per_h": sweep_off["deg_per_h"],
                            "compensated_deg_per_h": sweep_imp["deg_per_h"],
                            "worst_uncompensated_deg_per_h": sweep_off["worst_deg_per_h"],
                            "worst_compensated_deg_per_h": sweep_imp["worst_deg_per_h"],
                            "reduction_worst": sweep_off["worst_deg_per_h"] / max(sweep_imp["worst_deg_per_h"],
                                                                                  1e-300)},
            "conventional": {"Q_cmd": 0.0, "theta0_deg": list(CONVENTIONAL_THETA0_DEG),
                             "uncompensated_deg_per_h": conv_off["deg_per_h"],
                             "compensated_deg_per_h": conv_imp["deg_per_h"],
                             "worst_uncompensated_deg_per_h": conv_off["worst_deg_per_h"],
                             "worst_compensated_deg_per_h": conv_imp["worst_deg_per_h"]},
            "rotation": {"profile_s_deg_s": ROTATION_PROFILE, "input_angle_end_deg": float(truth_angle[-1]),
                         "readout_end_deg": float(readout[-1]),
                         "max_readout_error_deg": float(np.max(np.abs(readout - truth_angle)))},
        },
        "runs": {name: {"cycles": s.get("cycles"), "sim_s": s.get("sim_s"), "wall_s": s.get("wall_s"),
                        "frames": s.get("frames")} for name, s in done.items()},
        "wall_s": wall,
    }


def format_summary(s: dict[str, Any], out: Path) -> str:
    t, o, imp = s["truth"], s["observer"], s["improved"]
    d, ds, ids = s["drift"], s["drift_sweep"], imp["drift_sweep"]
    return "\n".join([
        f"{PROG} paper: done in {s['wall_s']:.0f} s -> {out}/summary.json, fig2.png ... fig8.png",
        f"  truth        omega_c {t['omega_c']:.5f} omega_s {t['omega_s']:.5f} rad/s, "
        f"tau_c {t['tau_c']:.6f} tau_s {t['tau_s']:.6f} 1/s",
        f"  paper        omega_hat {o['omega_hat_end_stage2'][0]:.5f} {o['omega_hat_end_stage2'][1]:.5f}, "
        f"tau_hat {o['tau_hat_end_stage3'][0]:.6f} {o['tau_hat_end_stage3'][1]:.6f}; "
        f"fig5 tau_hat {s['fig5']['tau_hat_end'][0]:.6f} {s['fig5']['tau_hat_end'][1]:.6f}; "
        f"fig6 error growth x{s['fig6']['omega_hat_error_growth']:.2f}",
        f"  improved     omega_hat {imp['omega_c']:.5f} {imp['omega_s']:.5f}, tau_hat {imp['tau_c']:.6f} "
        f"{imp['tau_s']:.6f} (max rel. error {max(imp['relative_error'].values()):.1e})",
        f"  drift theta0=0: {d['uncompensated_deg_per_h']:.4g} deg/h uncompensated, {d['compensated_deg_per_h']:.4g} "
        f"paper ({d['reduction']:.0f}x), {imp['drift']['compensated_deg_per_h']:.3g} improved",
        f"  worst over theta0: {ds['worst_uncompensated_deg_per_h']:.4g} uncompensated, "
        f"{ds['worst_compensated_deg_per_h']:.4g} paper, {ids['worst_compensated_deg_per_h']:.3g} improved; "
        f"Q_cmd=0: {imp['conventional']['worst_uncompensated_deg_per_h']:.4g} uncompensated, "
        f"{s['drift_conventional']['worst_compensated_deg_per_h']:.4g} paper, "
        f"{imp['conventional']['worst_compensated_deg_per_h']:.3g} improved",
        f"  rotation: readout error max {imp['rotation']['max_readout_error_deg']:.2e} deg over "
        f"{imp['rotation']['input_angle_end_deg']:.1f} deg input",
    ])
