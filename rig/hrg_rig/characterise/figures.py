"""The plots a lab puts in a report: ``allan.png`` (the Allan deviation, log-log, with the slopes' lines
and the figures read off them), ``scale_factor.png`` (the scale-factor error per rate, the residuals from the
line), ``bias_vs_theta.png`` (the bias against the initial pattern angle, with its fit), ``thermal.png`` (the
temperature profile above, the bias with the estimates held and tracked online below, the limit drawn)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .allan import ARW_TAU_S, RRW_TAU_S

ALLAN, SCALE_FACTOR, BIAS_VS_THETA, THERMAL = "allan.png", "scale_factor.png", "bias_vs_theta.png", "thermal.png"
BLUE, RED, GREEN, GREY = "#4477aa", "#cc3311", "#228833", "#777777"


def plot(results: dict[str, Any], out: Path, title: str, limits: dict[str, float] | None = None) -> list[Path]:
    """Every plot the results have data for, written into ``out``; the paths written.

    :param results: the procedures' results
    :param out: the output folder
    :param title: the plots' title (the spec's name)
    :param limits: the spec sheet's limits (:data:`.spec.LIMITS`), drawn where a plot shows their figure
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    st, rt, th = results.get("static"), results.get("rate_table"), results.get("theta_bias")
    if st:
        written.append(_allan(plt, st, out / ALLAN, title))
    if rt and rt.get("sf_ppm") is not None:
        written.append(_scale_factor(plt, rt, results.get("ramp"), out / SCALE_FACTOR, title))
    if th:
        written.append(_bias_vs_theta(plt, th, out / BIAS_VS_THETA, title))
    if results.get("thermal"):
        written.append(_thermal(plt, results["thermal"], (limits or {}).get("thermal_bias_deg_h"), out / THERMAL, title))
    return written


def _allan(plt, st: dict[str, Any], path: Path, title: str) -> Path:
    tau, sig = np.array(st["allan"]["tau_s"]), np.array(st["allan"]["adev_deg_h"])
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    ax.loglog(tau, sig, "o-", ms=3, color=BLUE, label="overlapping Allan deviation (allantools)")
    span = np.geomspace(min(tau[0], ARW_TAU_S), max(tau[-1], RRW_TAU_S), 50)
    lines = st["lines"]
    arw = lines["arw"]
    if "slope" in arw:
        ax.loglog(span, arw["sigma_deg_h"] * (span / ARW_TAU_S) ** -0.5, "--", color=RED, lw=1,
                  label=f"slope -1/2 (fitted over {arw['tau_from_s']:.3g}-{arw['tau_to_s']:.3g} s)")
        ax.plot([ARW_TAU_S], [arw["sigma_deg_h"]], "s", color=RED,
                label=f"ARW = {st['arw_deg_rt_h']:.3g} °/√h (σ at τ = 1 h)")
    bi = lines["bias_instability"]
    ax.axhline(bi["floor_deg_h"], color=GREEN, ls=":", lw=1)
    ax.plot([bi["tau_s"]], [bi["floor_deg_h"]], "^", color=GREEN,
            label=f"BI = {st['bias_instability_deg_h']:.3g} °/h (floor / 0.664"
                  f"{'' if bi['floor_reached'] else ', not reached: upper bound'})")
    rrw = lines["rrw"]
    if "slope" in rrw:
        ax.loglog(span, rrw["sigma_deg_h"] * (span / RRW_TAU_S) ** 0.5, "--", color=GREY, lw=1,
                  label=f"slope +1/2: RRW = {st['rrw_deg_h_rt_h']:.3g} °/h/√h (σ at τ = 3 h)")
    ax.set_xlabel("τ [s]")
    ax.set_ylabel("Allan deviation σ(τ) [°/h]")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{title}: static run, {st['samples']} samples at {st['sample_hz']:.3g} Hz "
                 f"({(st['window_s'][1] - st['window_s'][0]) / 3600:.3g} h)", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _scale_factor(plt, rt: dict[str, Any], ramp: dict[str, Any] | None, path: Path, title: str) -> Path:
    r = np.array(rt["rates_deg_s"])
    sf = np.array([math.nan if x is None else x for x in rt["sf_ppm"]], float)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6.4), sharex=True)
    a1.plot(r, sf, "o-", color=BLUE, label="rate table")
    a1.axhline(rt["scale_factor_ppm"], color=GREY, ls="--", lw=1,
               label=f"line's SF error {rt['scale_factor_ppm']:.3g} ppm")
    a1.set_ylabel("scale-factor error [ppm]")
    asym = rt.get("asymmetry_ppm")
    a1.set_title(f"{title}: rate table, SFN {rt['sfn_ppm']:.3g} ppm"
                 + (f", asymmetry {asym:.3g} ppm" if asym is not None else ""), fontsize=10)
    a2.plot(r, rt["residual_ppm_fs"], "o-", color=BLUE, label="rate table")
    if ramp and "input_deg_s" in ramp:
        x, y = np.array(ramp["input_deg_s"]), np.array(ramp["output_deg_s"])
        res = (y - (ramp["scale_factor"] * x + ramp["bias_deg_h"] / 3600.0)) / (ramp["scale_factor"] * np.max(np.abs(x)))
        a2.plot(x, res * 1e6, ".", ms=3, color=GREEN, label=f"ramp (SFN {ramp['sfn_ppm']:.3g} ppm)")
    a2.set_xlabel("input rate [°/s]")
    a2.set_ylabel("residual from the line [ppm of full scale]")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _bias_vs_theta(plt, th: dict[str, Any], path: Path, title: str) -> Path:
    x, y = np.array(th["theta_deg"]), np.array(th["bias_deg_h"])
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    ax.plot(x, y, "o", color=BLUE, label="bias at θ0")
    fit = th.get("fit")
    if fit:
        g = np.linspace(min(x.min(), 0.0), max(x.max(), 90.0), 200)
        ax.plot(g, fit["mean_deg_h"] + fit["amplitude_deg_h"] * np.sin(np.radians(2 * (g - fit["theta_p_deg"]))),
                "-", color=RED, lw=1, label=f"{fit['mean_deg_h']:.3g} + {fit['amplitude_deg_h']:.3g} "
                f"sin 2(θ0 {'−' if fit['theta_p_deg'] >= 0 else '+'} {abs(fit['theta_p_deg']):.3g}°) °/h")
    ax.set_xlabel("initial pattern angle θ0 [°]")
    ax.set_ylabel("bias [°/h]")
    ax.set_title(f"{title}: angle-dependent bias, peak {th['peak_deg_h']:.3g} °/h", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _thermal(plt, tm: dict[str, Any], limit: float | None, path: Path, title: str) -> Path:
    t = np.array(tm["t_s"]) / 3600.0
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(7.5, 7.6), sharex=True, gridspec_kw={"height_ratios": [1, 1.4, 1.4]})
    a1.plot(t, tm["temperature_k"], "o-", ms=3, color=RED)
    a1.set_ylabel("temperature [K]")
    a1.set_title(f"{title}: bias under the temperature profile (means over {tm['block_s']:g} s blocks)", fontsize=10)
    lag = tm.get("lag_s")
    a2.plot(t, tm["bias_fixed_deg_h"], "s-", ms=3, color=GREY,
            label=f"estimates held after the estimation window: peak {tm['bias_untracked_deg_h']:.3g} °/h")
    a3.plot(t, tm["bias_tracking_deg_h"], "o-", ms=3, color=BLUE,
            label=f"tracked online (forgetting {tm['forgetting_s']:g} s): peak {tm['bias_deg_h']:.3g} °/h"
                  + ("" if lag is None else f", lag {lag:.3g} s"))
    for a in (a2, a3):
        if limit is not None:
            a.axhline(limit, color=GREEN, ls="--", lw=1, label=f"limit ±{limit:g} °/h")
            a.axhline(-limit, color=GREEN, ls="--", lw=1)
        a.axhline(0.0, color="k", lw=0.5)
        a.set_ylabel("bias [°/h]")
        a.legend(fontsize=8)
    a3.set_xlabel("time from the measurement window's start [h]")
    for a in (a1, a2, a3):
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
