"""The latency budget's figures in README.md and docs/budget.png: the theory table and the lock-step sweep.

    scripts/budget                      # the theory at 1, 2, 4 kHz, the lock-step sweep (~2 min on 2 cores)
    scripts/budget --rates 1000 --readme '' --figure ''    # one rate, nothing written but OUT

The theory table is :mod:`hrg_rig.budget` at the default scenario (Table 1), pure; the measured rows are
``hrg-run latency --budget --schedules lockstep`` (deterministic: a rerun gives the same digits), from its
``OUT/budget.json``, and its ``OUT/budget.png`` is copied to docs/budget.png.  Both tables go into README.md
between the markers below (``tests/test_budget_report.py`` compares them with the code and with a rerun).
Real-time sweeps depend on the host's load and stay out of the markers.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from hrg_controller.config import resolve_controller
from hrg_emulator.config import resolve_emulator
from hrg_node import scenario

from . import budget, readme
from .readme import README

PROG = "scripts/budget"
RATES_HZ = (1000.0, 2000.0, 4000.0)
FIGURE = README.parent / "docs" / "budget.png"
THEORY = ("<!-- budget theory: begin (scripts/budget writes it) -->", "<!-- budget theory: end -->")
LOCKSTEP = ("<!-- budget lock-step: begin (scripts/budget writes it) -->", "<!-- budget lock-step: end -->")


def theory_config(hz: float) -> dict[str, Any]:
    """Both sides' resolved keys of the default scenario at a control rate, as ``hrg-run latency`` has them.

    :param hz: the control rate [Hz]
    :returns: the emulator's and the controller's resolved configuration, merged
    """
    flat = {**scenario.load(None, []), "run.cycle_hz": hz}
    return {**resolve_emulator(flat), **resolve_controller(flat)}


def _khz(hz: float) -> str:
    return f"{hz / 1e3:g} kHz"


def theory_table(rates: tuple[float, ...] = RATES_HZ) -> str:
    """The theory's table: per rate, the added delay d at which each loop first loses stability.

    :param rates: the control rates [Hz]
    :returns: a markdown table (:func:`hrg_rig.budget.first_unstable`, :func:`~hrg_rig.budget.critical_delay`,
        :func:`~hrg_rig.budget.fast_pole` with one cycle of delay)
    """
    lines = ["| rate | PLL, lock-step / real time | critical D of the PLL | PLL, one cycle of delay (D = 1) "
             "| θ-hold | amplitude | quadrature |",
             "|---|---|---|---|---|---|---|"]
    for hz in rates:
        loops = {lp.name: lp for lp in budget.loops(theory_config(hz))}
        pll = loops["pll"]
        crit = budget.critical_delay(pll)
        one = budget.fast_pole(pll, 1)
        cells = [_khz(hz), f"{budget.first_unstable(pll, 0)} / {budget.first_unstable(pll, 1)}",
                 f"{crit:.2f} cycles ({crit * 1e3 / hz:.2f} ms)",
                 f"{'unstable' if one >= 1.0 else 'damped'}, \\|z\\| = {one:.3f}"]
        cells += [f"{budget.first_unstable(loops[name], 0)} cycles" if name in loops else "-"
                  for name in ("theta_hold", "amplitude", "quadrature")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _decays(sweep: dict[str, Any]) -> str:
    parts = []
    for row in sweep["delays"]:
        fit = ("no fit" if row["measured_pole"] is None
               else f"{row['measured_pole']:.4f} / {row['theory_pole_at_step']:.4f}")
        parts.append(f"d = {row['d']}: {fit}{' (lost)' if row['lost'] else ''}")
    return "; ".join(parts)


def lockstep_table(report: dict[str, Any]) -> str:
    """The lock-step sweeps of a ``budget.json``, one row per rate.

    :param report: ``hrg-run latency --budget``'s ``OUT/budget.json``
    :returns: a markdown table: the first added delay at which lock was lost, the theory's, and per delay the
        measured per-cycle decay against the theory's at the step's E, Q
    """
    lines = ["| rate | PLL lost from (measured) | theory | measured decay \\|z\\| / theory at the step's E, Q |",
             "|---|---|---|---|"]
    for sweep in report["sweeps"].values():
        if sweep["schedule"] != "lockstep":
            continue
        lost = sweep["measured_first_unstable_d"]
        lines.append(f"| {_khz(sweep['cycle_hz'])} | {'not lost' if lost is None else f'd = {lost}'} | "
                     f"{sweep['theory_first_unstable_d']} | {_decays(sweep)} |")
    return "\n".join(lines)


def run_sweep(rates: tuple[float, ...], out: Path) -> dict[str, Any]:
    """``hrg-run latency --budget --schedules lockstep`` at the rates, its progress on stderr.

    :param rates: the control rates [Hz]
    :param out: its output folder
    :returns: its ``OUT/budget.json``
    :raises SystemExit: with its exit code if it fails
    """
    cmd = [sys.executable, "-m", "hrg_rig.harness", "latency", "--budget", "--schedules", "lockstep",
           "--rates", ",".join(f"{hz:g}" for hz in rates), "--out", str(out)]
    code = subprocess.run(cmd).returncode
    if code != 0:
        raise SystemExit(code)
    return json.loads((out / "budget.json").read_text())


def _rates(text: str) -> tuple[float, ...] | None:
    try:
        rates = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        return None
    return rates if rates and all(hz > 0 for hz in rates) else None


def main(argv: list[str] | None = None) -> int:
    """``scripts/budget``: the sweep run, the tables printed and written into the README, the figure copied.

    :param argv: the arguments (default ``sys.argv[1:]``)
    :returns: the exit code: 0, or 2 (one line, before any run) for bad arguments, a README without the
        markers or a figure without a folder
    :raises SystemExit: with the sweep's exit code if it fails
    """
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default=",".join(f"{hz:g}" for hz in RATES_HZ), metavar="HZ,...",
                    help="control rates (default 1000,2000,4000)")
    ap.add_argument("--out", default="out/budget", metavar="DIR", help="the sweep's folder (default out/budget)")
    ap.add_argument("--readme", default=str(README), help="README to write the tables into ('' for none)")
    ap.add_argument("--figure", default=str(FIGURE), help="where budget.png goes (default docs/budget.png, '' for "
                    "none)")
    a = ap.parse_args(argv)
    rates = _rates(a.rates)
    if rates is None:
        print(f"{PROG}: error: --rates: expected rates in Hz > 0, comma-separated, got {a.rates!r}", file=sys.stderr)
        return 2
    try:  # before the sweep: the README must have both blocks, the figure a folder
        for markers in (THEORY, LOCKSTEP) if a.readme else ():
            readme.read_between(Path(a.readme), *markers)
        if a.figure and not Path(a.figure).parent.is_dir():
            raise ValueError(f"--figure {a.figure}: no folder {Path(a.figure).parent}")
    except (OSError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out)
    report = run_sweep(rates, out)
    theory, measured = theory_table(rates), lockstep_table(report)
    print(f"{theory}\n\n{measured}")
    if a.readme:
        readme.write_between(Path(a.readme), *THEORY, theory)
        readme.write_between(Path(a.readme), *LOCKSTEP, measured)
    if a.figure:
        shutil.copyfile(out / "budget.png", a.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
