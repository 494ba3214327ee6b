"""A characterisation's report: the procedures' results, the spec sheet's figures and each limit's verdict
(``OUT/report.json``, strict JSON; ``OUT/rate.npz``, the static run's rate record)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .spec import LIMITS, Spec

REPORT = "report.json"
RATE = "rate.npz"


def figures(results: dict[str, Any]) -> dict[str, float | None]:
    """The spec sheet's figures (:data:`.spec.LIMITS`) from the procedures' results (None: not measured)."""
    st, rt = results.get("static") or {}, results.get("rate_table") or {}
    th, mr, on = results.get("theta_bias") or {}, results.get("max_rate") or {}, results.get("turn_on") or {}
    tm = results.get("thermal") or {}
    sf = [abs(x) for x in rt.get("sf_ppm") or [] if x is not None]
    out = {
        "arw_deg_rt_h": st.get("arw_deg_rt_h"),
        "bias_instability_deg_h": st.get("bias_instability_deg_h"),
        "rrw_deg_h_rt_h": st.get("rrw_deg_h_rt_h"),
        "bias_deg_h": st.get("bias_deg_h"),
        "sf_ppm": max(sf) if sf else None,
        "sfn_ppm": rt.get("sfn_ppm"),
        "asymmetry_ppm": rt.get("asymmetry_ppm"),
        "bias_vs_theta_deg_h": th.get("peak_deg_h"),
        "max_rate_deg_s": mr.get("max_rate_deg_s"),
        "turn_on_deg_h": on.get("repeatability_deg_h"),
        "thermal_bias_deg_h": tm.get("bias_deg_h"),
    }
    return {k: (None if v is None or not math.isfinite(v) else float(v)) for k, v in out.items()}


def verdicts(figs: dict[str, float | None], limits: dict[str, float]) -> dict[str, dict[str, Any]]:
    """Each limit of the spec sheet: the figure, the limit, whether it passes (a figure without a value
    fails its limit)."""
    out = {}
    for name, limit in limits.items():
        unit, kind, meaning = LIMITS[name]
        v = figs.get(name)
        ok = v is not None and (abs(v) <= limit if kind == "max" else v >= limit)
        out[name] = {"value": v, "limit": limit, "unit": unit, "kind": "<=" if kind == "max" else ">=",
                     "meaning": meaning, "pass": bool(ok)}
    return out


def build(spec: Spec, backend: str, firmware: list[str] | None, results: dict[str, Any],
          errors: dict[str, str], wall_s: float, sim_s: float) -> dict[str, Any]:
    """The whole report: the top-level figures (the issue's names), the procedures' results, the limits."""
    figs = figures(results)
    st, rt, th, on, tm = (results.get(k) or {} for k in ("static", "rate_table", "theta_bias", "turn_on", "thermal"))
    limits = verdicts(figs, spec.limits)
    return {
        "spec": str(spec.path), "backend": backend, "firmware": firmware,
        **{k: figs[k] for k in ("arw_deg_rt_h", "bias_instability_deg_h", "rrw_deg_h_rt_h", "sfn_ppm",
                                "asymmetry_ppm", "max_rate_deg_s")},
        "bias_deg_h": figs["bias_deg_h"],
        "allan": st.get("allan"),
        "rates_deg_s": rt.get("rates_deg_s"), "sf_ppm": rt.get("sf_ppm"),
        "bias_vs_theta": {"theta_deg": th["theta_deg"], "bias_deg_h": th["bias_deg_h"]} if th else None,
        "turn_on": {"seeds": on["seeds"], "bias_deg_h": on["bias_deg_h"],
                    "repeatability_deg_h": on["repeatability_deg_h"]} if on else None,
        "thermal": {k: tm[k] for k in ("t_s", "temperature_k", "bias_tracking_deg_h", "bias_fixed_deg_h")} if tm else None,
        "thermal_bias_deg_h": figs["thermal_bias_deg_h"],
        "thermal_bias_untracked_deg_h": tm.get("bias_untracked_deg_h"), "thermal_lag_s": tm.get("lag_s"),
        "figures": figs,
        "limits": limits,
        "passed": all(v["pass"] for v in limits.values()),
        "procedures": results,
        "errors": errors,
        "wall_s": wall_s, "sim_s": sim_s,
    }


def write_rate(path: Path, record: dict[str, np.ndarray]) -> None:
    """The static run's rate record: ``t`` [s, run time] and ``rate_deg_h``."""
    np.savez_compressed(path, t=record["t"], rate_deg_h=record["rate_deg_h"])
