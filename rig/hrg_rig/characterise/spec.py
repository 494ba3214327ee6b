"""A characterisation's spec: the gyro (a base scenario), the procedures to run and the spec sheet's
limits (a TOML file; ``scenarios/characterise.toml`` is the example, ``scenarios/characterise_smoke.toml``
the smallest).

    [characterise]
    scenario = "table1.toml"      # optional base scenario, relative to this file
    settle_s = 150.0              # run time before each measurement window (start-up, estimation, ...)
    sample_hz = 10.0              # the readout's sample rate (run.trace_hz; the bus: the telemetry's)

    [set]                         # scenario keys (dotted) of every run
    controller.theta_hold_until_s = 0.0

    [static]                      # Allan deviation of the readout's rate: ARW, BI, RRW
    measure_s = 10800.0
    [rate_table]                  # scale factor per rate, SFN, asymmetry; ramp_s: a ramp (bus only)
    rates_deg_s = [-100.0, -10.0, 10.0, 100.0]
    measure_s = 20.0
    ramp_s = 60.0                 # optional: 0 -> the largest |rate| over this time, after settle_s
    static_estimates = true       # optional (also theta_bias, max_rate): the static run's estimates handed on
    [theta_bias]                  # the bias at each initial pattern angle (plant.initial.theta_deg)
    theta0_deg = [0.0, 20.0, 40.0, 60.0, 80.0]
    measure_s = 60.0
    [max_rate]                    # the largest rate the gyro holds lock at, by bisection
    from_deg_s = 100.0            # held (checked)
    to_deg_s = 5000.0             # not held (checked)
    resolution_deg_s = 10.0
    sf_tolerance_ppm = 1000.0     # optional (default MAX_RATE_SF_TOLERANCE_PPM): held = E and Q locked, the
                                  # readout within this of the input rate
    measure_s = 10.0
    [turn_on]                     # the bias of each turn-on (electronics.seed), its spread
    seeds = [1, 2, 3, 4, 5]
    measure_s = 60.0
    [thermal]                     # the bias under a temperature profile, estimates held vs tracked online
    profile_k = [[300.0, 300.0], [3900.0, 310.0]]   # [[t, T], ...]: t [s] from the window's start, T [K]
    block_s = 100.0               # the bias's blocks
    measure_s = 4500.0
    [thermal.set]                 # the resonator's temperature coefficients (plant.tempco.*), of both runs
    plant.tempco.split_hz_per_k = 1e-7
    [thermal.tracking]            # optional: scenario keys of the tracking run alone
    controller.forgetting_s = 20.0

    [limits]                      # the spec sheet: each figure's limit (LIMITS)
    arw_deg_rt_h = 0.001

Each procedure table may hold a ``set`` table of scenario keys for its runs alone (``[rate_table.set]``), and
the thermal procedure a ``tracking`` table for its tracking run alone (its estimator's memory and excitation:
the held run keeps the calibration of ``[set]``).
Every run's scenario is checked as a single run's would be before the first one runs (:mod:`.procedures`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hrg_node import scenario
from hrg_node.scenario import ScenarioError
from hrg_node.setpoints import resolve_setpoints

# The spec sheet's figures (the report's names): unit, "max" (|figure| <= limit passes) or "min"
# (figure >= limit passes), meaning.
LIMITS = {
    "arw_deg_rt_h": ("deg/sqrt(h)", "max", "angle random walk (static)"),
    "bias_instability_deg_h": ("deg/h", "max", "bias instability (static)"),
    "rrw_deg_h_rt_h": ("deg/h/sqrt(h)", "max", "rate random walk (static)"),
    "bias_deg_h": ("deg/h", "max", "|bias| of the static run"),
    "sf_ppm": ("ppm", "max", "worst |scale-factor error| over the rate table"),
    "sfn_ppm": ("ppm", "max", "scale-factor nonlinearity over the rate table"),
    "asymmetry_ppm": ("ppm", "max", "|scale-factor asymmetry|"),
    "bias_vs_theta_deg_h": ("deg/h", "max", "peak |bias| over theta0"),
    "max_rate_deg_s": ("deg/s", "min", "largest rate held: amplitude and quadrature locked, the readout within "
                       "max_rate.sf_tolerance_ppm of the input"),
    "turn_on_deg_h": ("deg/h", "max", "turn-on bias repeatability (standard deviation over seeds)"),
    "thermal_bias_deg_h": ("deg/h", "max", "peak |bias| under the temperature profile, tracked online"),
}


@dataclass(frozen=True)
class Procedure:
    """One procedure of a spec: its measurement window's length, its own scenario keys, its parameters."""

    name: str
    measure_s: float
    set: dict[str, Any]
    params: dict[str, Any]


# Each procedure's parameters: name -> (kind, required); kinds: "rates" (a non-empty list of numbers),
# "seeds" (a non-empty list of ints >= 0), "positive" (a number > 0), "bool", "profile" (a non-empty list of
# [t >= 0 s, T K] pairs, times increasing), "table" (scenario keys, dotted or nested).  ``static_estimates = true``:
# the static run's final estimates (controller.estimates.*, :data:`hrg_node.scenario.ESTIMATE_KEYS`) are
# handed to the procedure's runs, their estimator off: a gyro calibrated at rest, then rotated.
PROCEDURES = {
    "static": {},
    "rate_table": {"rates_deg_s": ("rates", True), "ramp_s": ("positive", False), "static_estimates": ("bool", False)},
    "theta_bias": {"theta0_deg": ("rates", True), "static_estimates": ("bool", False)},
    "max_rate": {"from_deg_s": ("positive", True), "to_deg_s": ("positive", True),
                 "resolution_deg_s": ("positive", True), "sf_tolerance_ppm": ("positive", False),
                 "static_estimates": ("bool", False)},
    "turn_on": {"seeds": ("seeds", True)},
    "thermal": {"profile_k": ("profile", True), "block_s": ("positive", True), "tracking": ("table", False)},
}
CHARACTERISE_KEYS = {"scenario": str, "settle_s": (int, float), "sample_hz": (int, float)}


@dataclass(frozen=True)
class Spec:
    path: Path
    base: dict[str, Any]             # base scenario with [set] applied (flat, dotted keys)
    settle_s: float
    sample_hz: float
    procedures: dict[str, Procedure]  # in PROCEDURES' order
    limits: dict[str, float] = field(default_factory=dict)


def load(path: str | Path) -> Spec:
    """The spec at ``path``, checked (the module docstring).

    :raises ScenarioError: one line naming the file and the first bad table or key
    """
    path = Path(path)
    raw = scenario.read_toml(path, "characterisation spec")
    known = {"characterise", "set", "limits", *PROCEDURES}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ScenarioError(f"{path}: unknown table {unknown[0]!r} (tables: {', '.join(sorted(known))})")
    head = _table(raw, "characterise", path)
    for key, value in head.items():
        if key not in CHARACTERISE_KEYS:
            raise ScenarioError(f"{path}: unknown key characterise.{key} (known: {', '.join(CHARACTERISE_KEYS)})")
        if not isinstance(value, CHARACTERISE_KEYS[key]) or isinstance(value, bool):
            raise ScenarioError(f"{path}: characterise.{key} must be a {'string' if key == 'scenario' else 'number'}"
                                f", got {value!r}")
    settle, hz = head.get("settle_s", 0.0), head.get("sample_hz", 10.0)
    if not (_number(settle) and settle >= 0):
        raise ScenarioError(f"{path}: characterise.settle_s must be a time >= 0 [s], got {settle!r}")
    if not (_number(hz) and hz > 0):
        raise ScenarioError(f"{path}: characterise.sample_hz must be > 0 [Hz], got {hz!r}")
    base: dict[str, Any] = {}
    if "scenario" in head:
        base = scenario.load(path.parent / head["scenario"])
    base.update(scenario.flatten(_table(raw, "set", path)))
    procs = {name: _procedure(path, name, _table(raw, name, path)) for name in PROCEDURES if name in raw}
    if not procs:
        raise ScenarioError(f"{path}: names no procedure (tables: {', '.join(PROCEDURES)})")
    tb = procs.get("theta_bias")
    if tb is not None and not all(-90.0 <= x < 90.0 for x in tb.params["theta0_deg"]):
        raise ScenarioError(f"{path}: theta_bias.theta0_deg must be within [-90, 90) deg: the pattern angle is "
                            f"defined modulo 180 deg (docs/equations.md, note 8)")
    handed = [n for n, p in procs.items() if p.params.get("static_estimates")]
    if handed and "static" not in procs:
        raise ScenarioError(f"{path}: {handed[0]}.static_estimates needs a [static] procedure (its estimates)")
    mr = procs.get("max_rate")
    if mr is not None and not mr.params["from_deg_s"] < mr.params["to_deg_s"]:
        raise ScenarioError(f"{path}: max_rate.from_deg_s must be below max_rate.to_deg_s")
    th = procs.get("thermal")
    if th is not None:
        _check_thermal(path, base, th)
    limits = {}
    for key, limit in _table(raw, "limits", path).items():
        if key not in LIMITS:
            raise ScenarioError(f"{path}: unknown figure limits.{key} (figures: {', '.join(LIMITS)})")
        if not (_number(limit) and limit >= 0):
            raise ScenarioError(f"{path}: limits.{key} must be a limit >= 0, got {limit!r}")
        limits[key] = float(limit)
    return Spec(path, base, float(settle), float(hz), procs, limits)


def _procedure(path: Path, name: str, table: dict) -> Procedure:
    params = PROCEDURES[name]
    for key in table:
        if key not in ("measure_s", "set", *params):
            raise ScenarioError(f"{path}: unknown key {name}.{key} (known: measure_s, set, {', '.join(params)})")
    measure = table.get("measure_s")
    if not (_number(measure) and measure > 0):
        raise ScenarioError(f"{path}: {name}.measure_s must be a time > 0 [s], got {measure!r}")
    own = table.get("set", {})
    if not isinstance(own, dict):
        raise ScenarioError(f"{path}: {name}.set must be a table")
    out: dict[str, Any] = {}
    for key, (kind, required) in params.items():
        if key not in table:
            if required:
                raise ScenarioError(f"{path}: {name}.{key} is required")
            continue
        v = table[key]
        if kind == "rates":
            ok = isinstance(v, list) and v and all(_number(x) for x in v)
            v = [float(x) for x in v] if ok else v
        elif kind == "bool":
            ok = isinstance(v, bool)
        elif kind == "profile":
            ok = (isinstance(v, list) and v and all(isinstance(pt, list) and len(pt) == 2 and all(map(_number, pt))
                                                    and pt[0] >= 0 for pt in v)
                  and all(b[0] > a[0] for a, b in zip(v, v[1:])))
            v = [[float(x) for x in pt] for pt in v] if ok else v
        elif kind == "table":
            ok = isinstance(v, dict)
            v = scenario.flatten(v) if ok else v
        elif kind == "seeds":
            ok = isinstance(v, list) and v and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                                                   for x in v)
        else:
            ok = _number(v) and v > 0
            v = float(v) if ok else v
        if not ok:
            what = {"rates": "a non-empty list of numbers", "seeds": "a non-empty list of integers >= 0",
                    "profile": "a non-empty list of [t, K] pairs, t >= 0 [s] increasing",
                    "positive": "a number > 0", "bool": "true or false", "table": "a table of scenario keys"}[kind]
            raise ScenarioError(f"{path}: {name}.{key} must be {what}, got {table[key]!r}")
        out[key] = v
    return Procedure(name, float(measure), scenario.flatten(own), out)


def _check_thermal(path: Path, base: dict[str, Any], proc: Procedure) -> None:
    """The thermal procedure's: at least one whole block in its window, the profile its own (not
    ``plant.temperature_profile``), the improved estimator (whose window the tracking run keeps open)."""
    if proc.params["block_s"] > proc.measure_s:
        raise ScenarioError(f"{path}: thermal.block_s must be at most thermal.measure_s = {proc.measure_s:g} s "
                            f"(a whole block in the window), got {proc.params['block_s']:g}")
    for table in ("set", "tracking"):
        keys = proc.set if table == "set" else proc.params.get("tracking", {})
        if "plant.temperature_profile" in keys:
            raise ScenarioError(f"{path}: thermal.{table}.plant.temperature_profile: the procedure's profile is "
                                f"thermal.profile_k (times from the measurement window's start)")
        if table == "tracking" and "controller.improved_window_s" in keys:
            raise ScenarioError(f"{path}: thermal.tracking.controller.improved_window_s: the tracking run keeps "
                                f"the window open from where the base opens it")
    estimator = resolve_setpoints({**base, **proc.set})["controller.estimator"]
    if estimator != "improved":
        raise ScenarioError(f"{path}: thermal needs controller.estimator = \"improved\" (its tracking run keeps "
                            f"the improved estimator's window open), got {estimator!r}")


def _table(raw: dict, name: str, path: Path) -> dict:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise ScenarioError(f"{path}: {name} must be a table")
    return t


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
