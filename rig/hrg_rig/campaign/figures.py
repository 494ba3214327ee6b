"""A gyro's figures of merit from its closed-loop run (:mod:`hrg_rig.inprocess`), against its truth.

Times are run times [s] (t = 0 at the cold start).  The lock tolerances and criterion are the bus runs'
(:func:`hrg_emulator.verdict.settling`, :func:`~hrg_emulator.verdict.lock_report`), on the plant's truth.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hrg_emulator.config import plant_params
from hrg_emulator.verdict import lock_report, settling

from ..inprocess import DirectRun

DEG_H = math.degrees(1.0) * 3600.0  # (rad/s) -> (deg/h)


def truth(emu_cfg: dict[str, Any]) -> dict[str, float]:
    """The imperfection parameters the estimators estimate (eq. 6: omega_c, omega_s [rad/s]; tau_c, tau_s
    [1/s]) of the resolved emulator scenario."""
    pp = plant_params(emu_cfg)
    return {"omega_c": pp.omega_c, "omega_s": pp.omega_s, "tau_c": pp.tau_c, "tau_s": pp.tau_s}


def figures(run: DirectRun, emu_cfg: dict[str, Any], ctl_cfg: dict[str, Any], estimates_at_s: float | None,
            drift_window_s: tuple[float, float] | None) -> dict[str, float | None]:
    """settled_s, locked, omega_err_pct, tau_err_pct, drift_deg_h (hrg_rig.campaign.spec.FIGURES);
    None where a figure is not defined (not settled, no window asked, a window outside the run)."""
    e, c = run.emulator, run.controller
    E_cmd, Q_cmd = ctl_cfg["controller.E_cmd"], ctl_cfg["controller.Q_cmd"]
    out: dict[str, float | None] = {"settled_s": settling(e, E_cmd, Q_cmd, None)}
    cmd = {"E_cmd": E_cmd, "Q_cmd": Q_cmd, "theta_cmd_deg": None}
    out["locked"] = float(lock_report(e, cmd, {}, {**emu_cfg, "run.mode": "lockstep"})["locked"])
    out["omega_err_pct"] = out["tau_err_pct"] = None
    if estimates_at_s is not None and c["t"][0] <= estimates_at_s <= c["t"][-1]:
        i = int(np.argmin(np.abs(c["t"] - estimates_at_s)))
        tr = truth(emu_cfg)
        for name, (a, b) in (("omega_err_pct", ("omega_c", "omega_s")), ("tau_err_pct", ("tau_c", "tau_s"))):
            true = math.hypot(tr[a], tr[b])
            err = math.hypot(c[a][i] - tr[a], c[b][i] - tr[b])
            out[name] = 100.0 * err / true if true > 0 else None
    out["drift_deg_h"] = None
    if drift_window_s is not None:
        # the traced samples nearest the window's ends, inside it
        inside = np.flatnonzero((e["t"] >= drift_window_s[0]) & (e["t"] <= drift_window_s[1]))
        if len(inside) >= 2:
            a, b = inside[0], inside[-1]
            out["drift_deg_h"] = float((e["theta"][b] - e["theta"][a]) / (e["t"][b] - e["t"][a]) * DEG_H)
    return {k: (None if v is None or not math.isfinite(v) else float(v)) for k, v in out.items()}


def failures(fig: dict[str, float | None], limits: dict[str, float]) -> list[str]:
    """The figures over their limits (``locked``: any limit means the gyro must hold lock); a figure without
    a value fails its limit."""
    bad = []
    for name, limit in limits.items():
        v = fig.get(name)
        if v is None:
            bad.append(name)
        elif name == "locked":
            if v < 1.0:
                bad.append(name)
        elif abs(v) > limit:
            bad.append(name)
    return bad
