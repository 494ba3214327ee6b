"""Plots of a run: ``loops.png`` (E, Q, theta, delta-phi of the plant against time)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_loops(trace_path: Path, summary: dict[str, Any], out: Path) -> None:
    tr = np.load(trace_path)
    t = tr["t"]
    cmd = summary.get("commands", {})
    tol = summary.get("tolerances", {})
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    panels = [
        ("E", tr["E"], "energy E [-]", cmd.get("E_cmd"), (cmd.get("E_cmd") or 0) * tol.get("E_rel", 0)),
        ("Q", tr["Q"], "quadrature Q [-]", cmd.get("Q_cmd"), tol.get("Q_abs", 0)),
        ("theta", np.degrees(tr["theta"]), "pattern angle θ [deg]", cmd.get("theta_cmd_deg"),
         tol.get("theta_deg", 0)),
        ("dphi", np.degrees(tr["dphi"]), "phase error δφ [deg]", None, 0),
    ]
    for ax, (name, y, label, target, band) in zip(axes, panels):
        ax.plot(t, y, lw=1.0, color="C0", label="plant (emulator truth)")
        if target is not None:
            ax.axhline(target, color="k", ls="--", lw=0.8, label="command")
            if band:
                ax.axhspan(target - band, target + band, color="C2", alpha=0.15, label="tolerance")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    if summary.get("settled_s") is not None:
        for ax in axes:
            ax.axvline(summary["settled_s"], color="C3", lw=0.8, ls=":")
        axes[0].text(summary["settled_s"], axes[0].get_ylim()[1], f" settled {summary['settled_s']:.1f} s",
                     va="top", color="C3")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("time [s] (simulated)")
    scen = summary.get("config", {}).get("scenario", {})
    fig.suptitle(f"hrg-hil closed loop: {scen.get('run.cycle_hz', 0):g} Hz {scen.get('run.mode', '')}, "
                 f"bus {summary.get('config', {}).get('bus', {}).get('interface', '?')}, "
                 f"{summary.get('sim_s') or 0:.0f} s in {summary.get('wall_s', 0):.0f} s wall")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
