"""The procedures of a spec (IEEE Std 1431's), each a set of runs of the gyro and the figures read from
their angle readouts (:class:`.backends.Record`).

Every run is the spec's base scenario, the procedure's own keys (``[NAME.set]``), what the procedure varies,
``run.trace_hz`` = the spec's ``sample_hz`` and ``run.duration_s`` = ``settle_s`` + ``measure_s``; its
figures are read over the measurement window, the last ``measure_s`` of the run.  A rate is the slope of a
line fitted to the readout over the window (:func:`.backends.angle_rate`).

- static: the readout's rate, sample by sample (differences of the readout over each sample period), its
  Allan deviation and the figures read off its slopes (:mod:`.allan`), and its mean: the bias;
- rate_table: the readout's rate at each input rate (``plant.rate_deg_s``, held from the cold start) against
  the least-squares line through all (output = SF x input + bias): the scale-factor error of each rate,
  (output - bias) / input - 1 [ppm], the fit's, the nonlinearity (the largest residual from the line over
  the full-scale output [ppm]) and the asymmetry (SF+ - SF-) / ((SF+ + SF-) / 2) [ppm] of the lines through
  the bias over the positive and the negative rates; with ``ramp_s`` and a backend that runs a rate profile,
  a ramp from 0 to the largest |rate| after ``settle_s`` (held one block more), its output against its input
  over 1 s blocks (a lag of the readout behind the input reads as a bias there, and is fitted as one);
- theta_bias: the bias at each initial pattern angle (``plant.initial.theta_deg``, held there by the
  start-up's theta-hold command ``controller.theta_cmd_deg``), and the least-squares fit
  C + A sin 2(theta0 - theta_p) (a damping split's drift, docs/equations.md, section 4.1);
With ``static_estimates`` (rate_table, theta_bias, max_rate) a procedure's runs take the static run's final
estimates as their own (``controller.estimates.*``, estimator off): a gyro calibrated at rest, then rotated
(the kernel holds a rate from the cold start, and the estimator assumes a gyro at rest).

- max_rate: bisection between a rate held (``from_deg_s``) and one not held (``to_deg_s``), to
  ``resolution_deg_s``: the largest rate held (:func:`rate_held`: the amplitude and quadrature loops locked by
  the rig's verdict, the readout within ``sf_tolerance_ppm`` of the input);
- turn_on: the bias of each turn-on (``electronics.seed``) and their standard deviation;
- thermal: two runs under the temperature profile ``profile_k`` (``plant.temperature_profile``, its times
  from the measurement window's start, held at its first temperature before): "thermal_fixed", the
  estimator's window as the base says and its estimates then held, and "thermal_tracking", the window kept
  open to the run's end (the improved estimator, with its excitation, running on recursively while the
  gyro works: online tracking, with the ``tracking`` table's keys, e.g. its forgetting time); the bias of
  each over blocks of ``block_s``, the peak |bias| of each, and how far the tracking falls behind
  (:func:`thermal_lag`).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from hrg_controller.config import resolve_controller
from hrg_emulator.config import resolve_emulator
from hrg_emulator.thermal import TemperatureProfile
from hrg_node.scenario import ESTIMATE_KEYS
from hrg_node.setpoints import resolve_setpoints

from ..staging import estimates_keys
from .allan import adev, noise_figures
from .backends import Record, angle_rate
from .spec import Procedure, Spec

DEG_H = math.degrees(1.0) * 3600.0  # (rad/s) -> (deg/h)
RAMP_BLOCK_S = 1.0
# max_rate: a rate is held while the rig's lock verdict finds E and Q within their tolerances over its window
# and the readout follows the input within the spec's sf_tolerance_ppm (IEEE Std 1431's input rate limits: the
# range over which the output meets its scale factor); default 1000 ppm (an ideal gyro with the reference
# controller reads -116 ppm, README "Characterisation").  The PLL's Li is not judged there: under rotation the
# frequency split's 2 theta term turns under the PLL, whose phase error grows with the rate while the readout
# stays right (the Table-1 gyro, calibrated, at 100 deg/s: Li 6e-4 against the stationary tolerance of 1e-4,
# dphi 0.18 deg, E within 1.7e-4, Q within 1.9e-4 of their commands, the scale-factor error 0.0 ppm; at
# 1000 deg/s dphi 90 deg, E 33 % off, -9 %).
MAX_RATE_SF_TOLERANCE_PPM = 1000.0
ROTATION_CHECKS = ("E", "Q")


def scenario_of(spec: Spec, proc: Procedure, keys: dict[str, Any], measure_s: float | None = None,
                estimates: dict[str, float] | None = None) -> dict[str, Any]:
    """A run's scenario (flat): the base, the procedure's keys, the static run's ``estimates`` where the
    procedure takes them (its estimator off), ``keys``, the trace rate and the duration."""
    handed = {}
    if proc.params.get("static_estimates"):
        handed = {**estimates_keys(estimates or dict.fromkeys(ESTIMATE_KEYS, 0.0)), "controller.estimator": "off"}
    return {**spec.base, **proc.set, **handed, **keys, "run.trace_hz": spec.sample_hz,
            "run.duration_s": spec.settle_s + (proc.measure_s if measure_s is None else measure_s)}


def window(spec: Spec, proc: Procedure) -> tuple[float, float]:
    return spec.settle_s, spec.settle_s + proc.measure_s


def ramp_profile(spec: Spec, proc: Procedure) -> list[list[float]]:
    """The ramp's input-rate profile [[s, deg/s], ...]: 0 until ``settle_s``, then 0 -> the largest |rate|."""
    top = max(proc.params["rates_deg_s"], key=abs)
    return [[0.0, 0.0], [spec.settle_s, 0.0], [spec.settle_s + proc.params["ramp_s"], top]]


def plan(spec: Spec, profiles: bool, estimates: dict[str, float] | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """Every run of every procedure but max_rate's (those depend on each other), by procedure and name.

    :param profiles: whether the backend runs a rate profile (the ramp)
    :param estimates: the static run's final estimates, for the procedures that take them (None: zeros, a
        plan to check the scenarios by)
    """
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    procs = spec.procedures
    if "static" in procs:
        runs["static"] = {"static": scenario_of(spec, procs["static"], {})}
    if "rate_table" in procs:
        p = procs["rate_table"]
        table = runs["rate_table"] = {}
        for r in p.params["rates_deg_s"]:
            table[f"rate_{r:+g}"] = scenario_of(spec, p, {"plant.rate_deg_s": r}, estimates=estimates)
        if profiles and "ramp_s" in p.params:
            table["ramp"] = scenario_of(spec, p, {"plant.rate_deg_s": 0.0, "plant.rate_profile": ramp_profile(spec, p)},
                                        p.params["ramp_s"] + RAMP_BLOCK_S, estimates)  # a block more: the end
    if "theta_bias" in procs:
        runs["theta_bias"] = {f"theta_{th:g}": scenario_of(spec, procs["theta_bias"], {
            "plant.initial.theta_deg": th, "controller.theta_cmd_deg": th}, estimates=estimates)
            for th in procs["theta_bias"].params["theta0_deg"]}
    if "turn_on" in procs:
        runs["turn_on"] = {f"turn_on_{s}": scenario_of(spec, procs["turn_on"], {"electronics.seed": s})
                           for s in procs["turn_on"].params["seeds"]}
    if "thermal" in procs:
        runs["thermal"] = thermal_runs(spec)
    return runs


def thermal_runs(spec: Spec) -> dict[str, dict[str, Any]]:
    """The thermal procedure's two runs: "thermal_fixed" (the base's estimation window, its estimates then
    held) and "thermal_tracking" (the window kept open past the run's end, the ``tracking`` table's keys)."""
    p = spec.procedures["thermal"]
    profile = [[spec.settle_s + t, kelvin] for t, kelvin in p.params["profile_k"]]
    fixed = scenario_of(spec, p, {"plant.temperature_profile": profile})
    opened = resolve_setpoints(fixed)["controller.improved_window_s"][0]
    # the window's end in seconds after the start-up stage: beyond the run's end, it never closes
    track = {**fixed, **p.params.get("tracking", {}), "controller.improved_window_s": [opened, fixed["run.duration_s"]]}
    return {"thermal_fixed": fixed, "thermal_tracking": track}


def max_rate_run(spec: Spec, rate: float, estimates: dict[str, float] | None = None) -> tuple[str, dict[str, Any]]:
    return f"max_rate_{rate:g}", scenario_of(spec, spec.procedures["max_rate"], {"plant.rate_deg_s": rate},
                                             estimates=estimates)


def static(spec: Spec, rec: Record) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The static run's figures and its rate record (``t`` [s], ``rate_deg_h``)."""
    a, b = window(spec, spec.procedures["static"])
    inside = (rec.t >= a) & (rec.t <= b)
    t, ang = rec.t[inside], rec.angle[inside]
    if len(t) < 9:
        raise ValueError(f"static: {len(t)} readout samples in the window [{a:g}, {b:g}] s: too few for an "
                         f"Allan deviation")
    dt = np.diff(t)
    rate = np.diff(ang) / dt * DEG_H
    hz = 1.0 / float(np.median(dt))
    tau, sigma = adev(rate, hz)
    out = {"bias_deg_h": angle_rate(rec, (a, b)) * DEG_H, "locked": rec.locked, "window_s": [a, b],
           "sample_hz": hz, "samples": int(len(rate)), "estimates": rec.estimates, **noise_figures(tau, sigma),
           "allan": {"tau_s": tau.tolist(), "adev_deg_h": sigma.tolist()}}
    return out, {"t": 0.5 * (t[1:] + t[:-1]), "rate_deg_h": rate}


def rate_table(spec: Spec, recs: dict[str, Record]) -> dict[str, Any]:
    """The rate table's figures (module docstring) from its runs' records, by run name."""
    p = spec.procedures["rate_table"]
    w = window(spec, p)
    rin = np.array(p.params["rates_deg_s"], float)
    rout = np.array([angle_rate(recs[f"rate_{r:+g}"], w) for r in rin]) * math.degrees(1.0)  # deg/s
    locked = [recs[f"rate_{r:+g}"].locked for r in rin]
    out: dict[str, Any] = {"rates_deg_s": rin.tolist(), "output_deg_s": rout.tolist(), "locked": locked}
    if len(rin) < 2 or len(set(rin.tolist())) < 2:
        out["reason"] = "a scale factor's line needs two different rates"
        return out
    sf, bias = np.polyfit(rin, rout, 1)
    resid = rout - (sf * rin + bias)
    out["scale_factor"] = float(sf)
    out["scale_factor_ppm"] = float((sf - 1.0) * 1e6)
    out["bias_deg_h"] = float(bias * 3600.0)
    nz = rin != 0.0
    out["sf_ppm"] = [float(((o - bias) / r - 1.0) * 1e6) if r != 0 else None for r, o in zip(rin, rout)]
    out["residual_ppm_fs"] = (resid / (sf * np.max(np.abs(rin))) * 1e6).tolist()
    out["sfn_ppm"] = float(np.max(np.abs(resid)) / (abs(sf) * np.max(np.abs(rin))) * 1e6)
    pos, neg = nz & (rin > 0), nz & (rin < 0)
    if pos.any() and neg.any():
        sfp = float(np.sum((rout[pos] - bias) * rin[pos]) / np.sum(rin[pos] ** 2))
        sfn = float(np.sum((rout[neg] - bias) * rin[neg]) / np.sum(rin[neg] ** 2))
        out["sf_positive"], out["sf_negative"] = sfp, sfn
        out["asymmetry_ppm"] = (sfp - sfn) / ((sfp + sfn) / 2.0) * 1e6
    else:
        out["asymmetry_ppm"] = None
        out["asymmetry_reason"] = "needs positive and negative rates"
    return out


def ramp(spec: Spec, rec: Record | None, profiles: bool) -> dict[str, Any]:
    """The ramp's figures: its output against its input rate over 1 s blocks, the line through them."""
    p = spec.procedures["rate_table"]
    if "ramp_s" not in p.params:
        return {"reason": "no rate_table.ramp_s in the spec"}
    if not profiles or rec is None:
        return {"reason": "skipped: the kernel runs constant input rates only (plant.rate_profile needs the bus "
                          "backend: --backend bus or --firmware)"}
    prof = np.array(ramp_profile(spec, p), float)
    a, b = spec.settle_s, spec.settle_s + p.params["ramp_s"]
    edges = np.arange(a, b + 1e-9, RAMP_BLOCK_S)
    rin, rout = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        r = angle_rate(rec, (lo, hi))
        if math.isfinite(r):
            t = np.linspace(lo, hi, 101)
            rin.append(float(np.mean(np.interp(t, prof[:, 0], prof[:, 1]))))
            rout.append(math.degrees(r))
    rin_a, rout_a = np.array(rin), np.array(rout)
    if len(rin_a) < 3:
        return {"reason": f"{len(rin_a)} blocks of {RAMP_BLOCK_S:g} s in the ramp: too few"}
    sf, bias = np.polyfit(rin_a, rout_a, 1)
    resid = rout_a - (sf * rin_a + bias)
    top = float(np.max(np.abs(rin_a)))
    return {"input_deg_s": rin, "output_deg_s": rout, "locked": rec.locked, "scale_factor": float(sf),
            "scale_factor_ppm": float((sf - 1.0) * 1e6), "bias_deg_h": float(bias * 3600.0),
            "sfn_ppm": float(np.max(np.abs(resid)) / (abs(sf) * top) * 1e6)}


def theta_bias(spec: Spec, recs: dict[str, Record]) -> dict[str, Any]:
    """The bias at each theta0, and the fit C + A sin 2(theta0 - theta_p) where three angles or more."""
    p = spec.procedures["theta_bias"]
    w = window(spec, p)
    th = np.array(p.params["theta0_deg"], float)
    bias = np.array([angle_rate(recs[f"theta_{x:g}"], w) for x in th]) * DEG_H
    out: dict[str, Any] = {"theta_deg": th.tolist(), "bias_deg_h": bias.tolist(),
                           "locked": [recs[f"theta_{x:g}"].locked for x in th],
                           "peak_deg_h": float(np.max(np.abs(bias)))}
    if len(set(np.mod(th, 180.0).tolist())) >= 3:
        x = np.radians(2.0 * th)
        (c, s, m), *_ = np.linalg.lstsq(np.column_stack([np.sin(x), -np.cos(x), np.ones_like(x)]), bias, rcond=None)
        # c sin 2th - s cos 2th = A sin 2(th - th_p) with A cos 2th_p = c, A sin 2th_p = s
        out["fit"] = {"amplitude_deg_h": float(math.hypot(c, s)), "theta_p_deg": float(math.degrees(math.atan2(s, c)) / 2),
                      "mean_deg_h": float(m), "form": "mean + amplitude sin 2(theta0 - theta_p)"}
    return out


def turn_on(spec: Spec, recs: dict[str, Record]) -> dict[str, Any]:
    p = spec.procedures["turn_on"]
    w = window(spec, p)
    seeds = p.params["seeds"]
    bias = np.array([angle_rate(recs[f"turn_on_{s}"], w) for s in seeds]) * DEG_H
    return {"seeds": list(seeds), "bias_deg_h": bias.tolist(), "locked": [recs[f"turn_on_{s}"].locked for s in seeds],
            "mean_deg_h": float(np.mean(bias)),
            "repeatability_deg_h": float(np.std(bias, ddof=1)) if len(bias) > 1 else 0.0}


def max_rate(spec: Spec, run: Callable[[str, dict[str, Any]], Record],
             estimates: dict[str, float] | None = None) -> dict[str, Any]:
    """The bisection for the largest rate held, each step one run through ``run(name, flat)``."""
    p = spec.procedures["max_rate"].params
    lo, hi = p["from_deg_s"], p["to_deg_s"]
    tried: list[list[Any]] = []

    def held(rate: float) -> bool:
        ok, sf, reason = rate_held(spec, rate, run(*max_rate_run(spec, rate, estimates)))
        tried.append([rate, ok, sf, reason])
        return ok

    out: dict[str, Any] = {"tried": tried, "tried_columns": ["rate_deg_s", "held", "sf_ppm", "reason"],
                           "resolution_deg_s": p["resolution_deg_s"],
                           "sf_tolerance_ppm": p.get("sf_tolerance_ppm", MAX_RATE_SF_TOLERANCE_PPM)}
    if not held(lo):
        out.update(max_rate_deg_s=None, reason=f"lock not held at from_deg_s = {lo:g} deg/s")
        return out
    if held(hi):
        out.update(max_rate_deg_s=hi, reason=f"lock held at to_deg_s = {hi:g} deg/s: the maximum is above it")
        return out
    while hi - lo > p["resolution_deg_s"]:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if held(mid) else (lo, mid)
    out["max_rate_deg_s"] = lo
    out["lost_at_deg_s"] = hi
    return out


def rate_held(spec: Spec, rate: float, rec: Record) -> tuple[bool, float | None, str | None]:
    """Whether a max_rate run held its rate (:data:`MAX_RATE_SF_TOLERANCE_PPM`).

    :param spec: the spec (its max_rate window and ``sf_tolerance_ppm``)
    :param rate: the run's input rate [deg/s]
    :param rec: its record
    :returns: (held, the readout's scale-factor error over the window [ppm] or None, why not held or None)
    """
    tol = spec.procedures["max_rate"].params.get("sf_tolerance_ppm", MAX_RATE_SF_TOLERANCE_PPM)
    out = angle_rate(rec, window(spec, spec.procedures["max_rate"]))
    sf = (math.degrees(out) / rate - 1.0) * 1e6 if math.isfinite(out) else None
    why = []
    if rec.checks is None or not all(c in rec.checks for c in ROTATION_CHECKS):
        if not rec.locked:
            why.append("lock lost (the rig's verdict)")
    else:
        why += [f"{c} out of tolerance" for c in ROTATION_CHECKS if not rec.checks[c]]
    if sf is None or not abs(sf) <= tol:
        why.append(f"the readout {'missing' if sf is None else f'{sf:.4g} ppm'} off the input (tolerance {tol:g} ppm)")
    return not why, sf, "; ".join(why) or None


def thermal(spec: Spec, recs: dict[str, Record]) -> dict[str, Any]:
    """The thermal procedure's figures from its two runs' records (module docstring): per block of
    ``block_s`` from the window's start, its middle [s from the window's start], the resonator's mean
    temperature over it (the profile through ``plant.thermal_time_constant_s``) and each run's bias; the peak
    |bias| of each; the lag (:func:`thermal_lag`)."""
    p = spec.procedures["thermal"]
    a = spec.settle_s
    block = p.params["block_s"]
    n = int(p.measure_s / block + 1e-9)   # whole blocks
    runs = thermal_runs(spec)
    lag_s = resolve_emulator(runs["thermal_fixed"])["plant.thermal_time_constant_s"]
    resonator = TemperatureProfile(p.params["profile_k"], lag_s)
    fixed, track = recs["thermal_fixed"], recs["thermal_tracking"]
    edges = a + block * np.arange(n + 1)
    b_fixed = [angle_rate(fixed, (lo, hi)) * DEG_H for lo, hi in zip(edges[:-1], edges[1:])]
    b_track = [angle_rate(track, (lo, hi)) * DEG_H for lo, hi in zip(edges[:-1], edges[1:])]
    if not np.all(np.isfinite(b_fixed + b_track)):
        raise ValueError(f"thermal: a block of {block:g} s holds fewer than 2 readout samples (block_s too short)")
    grid = np.linspace(0.0, n * block, n * LAG_GRID + 1)    # from the window's start [s]
    kelvin = np.array([resonator(t) for t in grid])
    lag = thermal_lag(grid, kelvin, block, np.array(b_fixed), np.array(b_track))
    return {"t_s": (block * (np.arange(n) + 0.5)).tolist(), "temperature_k": _block_means(kelvin, n).tolist(),
            "bias_fixed_deg_h": b_fixed, "bias_tracking_deg_h": b_track, "block_s": block,
            "window_s": [a, a + p.measure_s], "locked": {"fixed": fixed.locked, "tracking": track.locked},
            "forgetting_s": float(resolve_controller(runs["thermal_tracking"])["controller.forgetting_s"]),
            "bias_deg_h": float(np.max(np.abs(b_track))), "bias_untracked_deg_h": float(np.max(np.abs(b_fixed))),
            **lag}


LAG_GRID = 100   # the temperature's samples a block for the lag's fit


def _block_means(x: np.ndarray, n: int) -> np.ndarray:
    """The means over each of ``n`` blocks of samples ``x`` on a grid of ``n * LAG_GRID + 1`` points, each
    block's ends included (the trapezoid rule)."""
    seg = 0.5 * (x[1:] + x[:-1])
    return seg.reshape(n, -1).mean(axis=1)


def seen_through_forgetting(t: np.ndarray, x: np.ndarray, lag_s: float) -> np.ndarray:
    """``x`` (piecewise linear between the samples at ``t``) as an exponential forgetting of time constant
    ``lag_s`` sees it: x_hat' = (x - x_hat) / lag_s, x_hat = x at the start (exact between the samples)."""
    if lag_s <= 0.0:
        return x.copy()
    out = np.empty_like(x)
    out[0] = x[0]
    dt = np.diff(t)
    a = np.exp(-dt / lag_s)
    slope = np.diff(x) / dt
    for i in range(len(dt)):
        out[i + 1] = x[i + 1] - slope[i] * lag_s + (out[i] - x[i] + slope[i] * lag_s) * a[i]
    return out


def thermal_lag(t: np.ndarray, kelvin: np.ndarray, block_s: float, b_fixed: np.ndarray,
                b_track: np.ndarray) -> dict[str, Any]:
    """How far the tracking falls behind, from the temperature T [K] on a grid ``t`` [s from the window's
    start] of :data:`LAG_GRID` points a block and the two runs' block biases [deg/h].

    With the estimates held the bias follows the parameters, linear in T: b_fixed = c0 + beta T, beta
    [deg/h/K] the least-squares line's slope through the blocks.  An exponentially forgetting estimator of
    time constant L estimates the parameters of T_hat, T seen through e^(-u/L) / L (:func:`seen_through_forgetting`:
    on a ramp T' it is T(t - L), a few L into it), so its compensation leaves b_track = c + beta (T - T_hat)
    (beta T' L on a ramp).  ``lag_s`` is the L whose block means of that fit b_track best (least squares, c
    free: the tracked run's own bias), searched over [0, the window].

    :returns: ``lag_s`` (None, with ``lag_reason``, where the temperature or the held bias does not change),
        ``bias_per_k_deg_h`` (beta), ``lag_offset_deg_h`` (c)
    """
    from scipy.optimize import minimize_scalar

    n = len(b_fixed)
    out: dict[str, Any] = {"lag_s": None, "bias_per_k_deg_h": None, "lag_offset_deg_h": None}
    means = _block_means(kelvin, n)
    if n < 2 or np.ptp(kelvin) == 0.0:
        out["lag_reason"] = "the temperature does not change over the window's blocks"
        return out
    beta = float(np.polyfit(means, b_fixed, 1)[0]) if np.ptp(means) > 0 else 0.0
    out["bias_per_k_deg_h"] = beta
    if beta == 0.0:
        out["lag_reason"] = "the bias with the estimates held does not change with the temperature"
        return out

    def fit(lag: float) -> tuple[float, float]:
        model = beta * _block_means(kelvin - seen_through_forgetting(t, kelvin, lag), n)
        c = float(np.mean(b_track - model))
        return float(np.sum((b_track - model - c) ** 2)), c

    best = minimize_scalar(lambda lag: fit(lag)[0], bounds=(0.0, float(t[-1])), method="bounded",
                           options={"xatol": 1e-3 * block_s})
    out["lag_s"], out["lag_offset_deg_h"] = float(best.x), fit(float(best.x))[1]
    return out
