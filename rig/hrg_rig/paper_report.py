"""The paper's figures in README.md, docs/paper.json and docs/*.png, from a ``hrg-run paper`` run's folder.

    hrg-run paper --out out/paper       # every run of section 5 (see README.md for how long)
    scripts/paper_readme out/paper      # its figures into the README, docs/paper.json, docs/fig3.png ...

:func:`figures` takes the numbers README.md states from the run's ``summary.json``
(:func:`hrg_rig.commands.paper.summarise`), :func:`render` writes the README's block from them, between the
markers below; ``docs/paper.json`` keeps them with the run's provenance, and ``tests/test_paper_report.py``
compares the block with :func:`render` of it and the Fig. 6 figure with a rerun of that run (lock-step runs
are deterministic).  The run's wall time depends on the host's load: it is stated as measured, with the load.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any

from hrg_node.cli import write_json

from . import readme
from .readme import README

PROG = "scripts/paper_readme"
BEGIN = "<!-- paper: begin (scripts/paper_readme writes it from hrg-run paper's summary.json) -->"
END = "<!-- paper: end -->"
DOCS = README.parent / "docs"
FIGURES = ("fig3.png", "fig4.png", "drift_sweep.png")  # the run's figures README.md shows, copied to docs/
PARAMS = ("omega_c", "omega_s", "tau_c", "tau_s")
RUNAWAY_DEG = 1.0  # a pattern that turns more than this in a drift run (drift_s) has run away


def _relative(est: dict[str, float], truth: dict[str, float], keys) -> float:
    return max(abs(est[k] - truth[k]) / abs(truth[k]) for k in keys)


def _sweep(theta0, off, comp) -> dict[str, Any]:
    worst = max(range(len(comp)), key=comp.__getitem__)
    return {"theta0_deg": list(theta0), "uncompensated_deg_per_h": list(off), "compensated_deg_per_h": list(comp),
            "worst_uncompensated_deg_per_h": max(off), "worst_compensated_deg_per_h": comp[worst],
            "worst_compensated_theta0_deg": theta0[worst]}


def figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The numbers README.md states of a paper run.

    :param summary: the run's ``summary.json`` (:func:`hrg_rig.commands.paper.summarise`, with its provenance)
    :returns: strict-JSON figures: ``truth``; ``paper`` and ``improved``, the estimates and their largest
        relative errors; ``fig3`` (the omega observer's settling time and its worst steady error), ``fig4``,
        ``fig5`` (tau_hat), ``fig6`` (the error growth); ``drift``, the paper's and the improved compensation
        from theta0 = 0, and over theta0 at the estimation point (``sweep_*``) and in conventional operation
        (``conventional_*``); ``drift_s``, a drift run's length after its start-up [s]; ``rotation``; ``runs``
        (how many) and ``wall_s`` as measured; ``provenance``
    :raises KeyError: if ``summary`` lacks a key ``hrg-run paper`` writes
    :raises TypeError: if a value is not of its type
    """
    truth = {k: float(summary["truth"][k]) for k in PARAMS}
    obs, imp = summary["observer"], summary["improved"]
    paper = dict(zip(PARAMS, [*obs["omega_hat_end_stage2"], *obs["tau_hat_end_stage3"]]))
    steady = max(PARAMS[:2], key=lambda k: abs(paper[k] - truth[k]))
    fig5 = dict(zip(PARAMS[2:], summary["fig5"]["tau_hat_end"]))
    ds, ids = summary["drift_sweep"], imp["drift_sweep"]
    conv, iconv = summary["drift_conventional"], imp["conventional"]
    rot = imp["rotation"]
    return {
        "truth": truth,
        "paper": {**paper, "omega_max_relative_error": _relative(paper, truth, PARAMS[:2]),
                  "tau_max_relative_error": _relative(paper, truth, PARAMS[2:])},
        "improved": {**{k: float(imp[k]) for k in PARAMS}, "max_relative_error": max(imp["relative_error"].values())},
        "fig3": {"omega_settle_s": obs["omega_settle_s"], "steady_error_key": steady,
                 "steady_error_rad_s": abs(paper[steady] - truth[steady])},
        "fig4": {"tau_hat": obs["tau_hat_end_stage3"]},
        "fig5": {"tau_hat": summary["fig5"]["tau_hat_end"], "max_relative_error": _relative(fig5, truth, PARAMS[2:])},
        "fig6": dict(summary["fig6"]),
        "drift": {"uncompensated_deg_per_h": summary["drift"]["uncompensated_deg_per_h"],
                  "paper_deg_per_h": summary["drift"]["compensated_deg_per_h"],
                  "paper_reduction": summary["drift"]["reduction"],
                  "improved_deg_per_h": imp["drift"]["compensated_deg_per_h"]},
        "sweep_paper": _sweep(ds["theta0_deg"], ds["uncompensated_deg_per_h"], ds["compensated_deg_per_h"]),
        "sweep_improved": _sweep(ids["theta0_deg"], ids["uncompensated_deg_per_h"], ids["compensated_deg_per_h"]),
        "conventional_paper": _sweep(conv["theta0_deg"], conv["uncompensated_deg_per_h"],
                                     conv["compensated_deg_per_h"]),
        "conventional_improved": _sweep(iconv["theta0_deg"], iconv["uncompensated_deg_per_h"],
                                        iconv["compensated_deg_per_h"]),
        "rotation": {"rates_deg_s": list(dict.fromkeys(r for _, r in rot["profile_s_deg_s"] if r != 0.0)),
                     "input_angle_end_deg": rot["input_angle_end_deg"],
                     "max_readout_error_deg": rot["max_readout_error_deg"]},
        "drift_s": summary["runs"]["drift_paper_0"]["sim_s"] - summary["startup_s"],  # after the start-up
        "runs": len(summary["runs"]),
        "wall_s": float(summary["wall_s"]),
        "provenance": dict(summary["provenance"]),
    }


def _num(x: float) -> str:
    """Two significant digits; whole numbers from 10 on, exponent notation below 1e-3."""
    if abs(x) >= 10.0:
        return f"{x:.0f}"
    return f"{x:.2g}" if abs(x) >= 1e-3 else f"{x:.1e}"


def _nums(xs) -> str:
    return ", ".join(_num(x) for x in xs)


def _rate(r: float) -> str:
    return f"{'+' if r > 0 else '−'}{abs(r):g} °/s"


def _where(theta0, chosen) -> str:
    """'at every θ0', 'at no θ0' or 'at θ0 = 70°, 80°'."""
    if not chosen:
        return "at no θ0"
    if len(chosen) == len(theta0):
        return "at every θ0"
    return "at θ0 = " + ", ".join(f"{th}°" for th in chosen)


def _span(theta0) -> str:
    """'0°…80°', or '0°, 20°…80°' where the step is not 10°."""
    step = theta0[1] - theta0[0]
    return f"{theta0[0]}°…{theta0[-1]}°" if step == 10 else f"{theta0[0]}°, {theta0[1]}°…{theta0[-1]}°"


def render(fig: dict[str, Any]) -> str:
    """The README's block: the measured table and what each figure shows.

    :param fig: :func:`figures` (or ``docs/paper.json``)
    :returns: markdown, without the markers
    """
    t, p, imp, d = fig["truth"], fig["paper"], fig["improved"], fig["drift"]
    sp, si, cp, ci = fig["sweep_paper"], fig["sweep_improved"], fig["conventional_paper"], fig["conventional_improved"]
    f3, f6, rot, prov = fig["fig3"], fig["fig6"], fig["rotation"], fig["provenance"]
    load, cpus = prov["load_avg"][-1], prov["cpus"]
    busy = ", a high load: the machine was shared with other jobs" if load > cpus else ""
    th, cth, drift_h = sp["theta0_deg"], cp["theta0_deg"], fig["drift_s"] / 3600.0
    worse = [a for a, off, c in zip(th, sp["uncompensated_deg_per_h"], sp["compensated_deg_per_h"]) if c > off]
    runaway = [(a, c * drift_h) for a, c in zip(th, sp["compensated_deg_per_h"]) if c * drift_h > RUNAWAY_DEG]
    conv_worse = [a for a, off, c in zip(cth, cp["uncompensated_deg_per_h"], cp["compensated_deg_per_h"]) if c > off]
    turned = (f" (θ turns {', '.join(f'{_num(deg)}°' for _, deg in runaway)} in the {fig['drift_s']:g} s)"
              if runaway else "")
    digits5 = int(-math.log10(max(fig["fig5"]["max_relative_error"], 1e-16)))
    sub = {"omega_c": "ω_c", "omega_s": "ω_s"}
    lines = [
        f"Measured (`hrg-run paper`, 2 kHz lock-step, {fig['runs']} runs in {fig['wall_s'] / 60:.0f} min on "
        f"{cpus} cores at load average ~{load:.0f} over its last 15 min{busy}; lock-step runs are deterministic, "
        "a rerun on any bus gives the same digits):",
        "",
        "| | truth | paper (eq. 6-19) | improved |",
        "|---|---|---|---|",
        f"| ω_c [rad/s] | {t['omega_c']:.5f} | {p['omega_c']:.5f} (end of stage 2) | {imp['omega_c']:.5f} |",
        f"| ω_s [rad/s] | {t['omega_s']:.5f} | {p['omega_s']:.5f} | {imp['omega_s']:.5f} |",
        f"| τ_c [1/s] | {t['tau_c']:.6f} | {p['tau_c']:.6f} (end of stage 3) | {imp['tau_c']:.6f} |",
        f"| τ_s [1/s] | {t['tau_s']:.6f} | {p['tau_s']:.6f} | {imp['tau_s']:.6f} |",
        f"| max relative error | | {p['omega_max_relative_error'] * 100:.0f} % (ω), "
        f"{p['tau_max_relative_error'] * 100:.0f} % (τ) | {imp['max_relative_error']:.1e} |",
        f"| drift from θ0 = 0, Ω = 0, Q_cmd = 0.01 [°/h] (uncompensated {d['uncompensated_deg_per_h']:.0f}) | | "
        f"{_num(d['paper_deg_per_h'])} ({d['paper_reduction']:.0f}x less) | {d['improved_deg_per_h']:.1e} |",
        f"| worst drift over θ0 = {_span(th)}, Q_cmd = 0.01 [°/h] (uncompensated "
        f"{sp['worst_uncompensated_deg_per_h']:.0f}) | | {_num(sp['worst_compensated_deg_per_h'])} (at θ0 = "
        f"{sp['worst_compensated_theta0_deg']}°) | {si['worst_compensated_deg_per_h']:.1e} |",
        f"| worst drift over θ0 = {_span(cth)}, conventional Q_cmd = 0 [°/h] (uncompensated "
        f"{cp['worst_uncompensated_deg_per_h']:.0f}) | | {_num(cp['worst_compensated_deg_per_h'])} | "
        f"{ci['worst_compensated_deg_per_h']:.1e} |",
        f"| angle readout under rotation ({', '.join(_rate(r) for r in rot['rates_deg_s'])}; "
        f"{rot['input_angle_end_deg']:.0f}° in all) | | | max error {rot['max_readout_error_deg']:.1e}° |",
        "",
        f"- **Fig. 3**: ω̂ converges within {math.ceil(f3['omega_settle_s'] * 10) / 10:g} s of the stage-2 start to a "
        f"steady error of {f3['steady_error_rad_s']:.3f} rad/s on {sub[f3['steady_error_key']]}.",
        f"- **Fig. 4**: τ̂ is poor: it stays at ~0 ({_nums(fig['fig4']['tau_hat'])} 1/s).",
        f"- **Fig. 5**: with the exact ω, τ̂ = ({fig['fig5']['tau_hat'][0]:.6f}, {fig['fig5']['tau_hat'][1]:.6f}) 1/s, "
        f"the truth to {digits5} digits.",
        f"- **Fig. 6**: with Q_cmd = 0, ‖ω − ω̂‖ grows {f6['omega_hat_error_growth']:.1f}x in 40 s "
        f"({f6['initial_error_norm']:.2f} → {f6['final_error_norm']:.1f} rad/s): it diverges.",
        f"- **Figs. 7-8**: from θ0 = 0 the pattern drifts {d['uncompensated_deg_per_h']:.0f} °/h without compensation "
        f"and {_num(d['paper_deg_per_h'])} °/h with the paper's estimates: {d['paper_reduction']:.0f}x less.",
        "- **Elsewhere on the circle** the paper's estimates fare much worse: "
        f"{_nums(sp['compensated_deg_per_h'])} °/h for θ0 = {th[0]}°, {th[1]}°, …, {th[-1]}°, worse than no compensation {_where(th, worse)}. Their errors "
        "cancel in θ' only while Q stays at Q_cmd; once θ moves, the quadrature loop lags behind the turning "
        "quadrature drive, Q leaves Q_cmd and the cancellation breaks — the pattern runs away "
        f"{_where(th, [a for a, _ in runaway])}{turned}. In conventional operation (Q_cmd = 0) they make the "
        f"drift worse {_where(cth, conv_worse)}: {_nums(cp['compensated_deg_per_h'])} °/h against "
        f"{_nums(cp['uncompensated_deg_per_h'])} °/h uncompensated (θ0 = {cth[0]}°, {cth[1]}°, …, {cth[-1]}°).",
    ]
    return "\n".join(lines)


def _read_summary(out: Path) -> dict[str, Any]:
    if not out.is_dir():
        raise ValueError(f"{out}: no such folder")
    path = out / "summary.json"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (hrg-run paper --out {out} writes it at its end)")
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not readable as JSON: {exc}") from None
    if not isinstance(summary, dict):
        raise ValueError(f"{path}: not hrg-run paper's summary (not a JSON object)")
    return summary


def main(argv: list[str] | None = None) -> int:
    """``scripts/paper_readme OUT``: a paper run's figures into docs/paper.json, the README's block and docs/.

    :param argv: the arguments (default ``sys.argv[1:]``)
    :returns: 0, or 2 (one line, nothing written) for a folder without a paper run's ``summary.json`` or
        figures, a summary without a key :func:`figures` needs, a README without the markers
    """
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    ap.add_argument("out", metavar="OUT", help="the folder of hrg-run paper --out OUT")
    ap.add_argument("--readme", default=str(README), help="README to write the block into (default README.md)")
    ap.add_argument("--docs", default=str(DOCS), help="where paper.json and the figures go (default docs/)")
    a = ap.parse_args(argv)
    out, docs, path = Path(a.out), Path(a.docs), Path(a.readme)
    try:  # everything checked before anything is written
        readme.read_between(path, BEGIN, END)
        summary = _read_summary(out)
        try:
            fig = figures(summary)
            block = render(fig)
        except (KeyError, TypeError, IndexError, ValueError, ArithmeticError) as exc:
            raise ValueError(f"{out / 'summary.json'}: not hrg-run paper's summary ({type(exc).__name__}: "
                             f"{exc})") from None
        for name in FIGURES:
            if not (out / name).is_file():
                raise ValueError(f"{out / name}: no such file")
        if not docs.is_dir():
            raise ValueError(f"--docs {docs}: no such folder")
    except (OSError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    write_json(docs / "paper.json", json.loads(json.dumps(fig, sort_keys=True)))  # sorted: stable diffs
    readme.write_between(path, BEGIN, END, block)
    for name in FIGURES:
        shutil.copyfile(out / name, docs / name)
    print(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
