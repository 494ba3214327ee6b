"""A campaign's results: one table row per gyro (CSV), a strict-JSON summary, histograms and scatter plots."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from .spec import FIGURES, Spec

TABLE = "gyros.csv"
SUMMARY = "summary.json"
HISTOGRAMS = "figures.png"
SCATTER = "scatter.png"
MAX_LISTED_FAILURES = 100
LOG_HISTOGRAM_RANGE = 100.0  # a positive figure spanning more than this ratio (with its limit) is binned in log


def columns(spec: Spec) -> list[str]:
    return ["gyro", *sorted(spec.vary), *FIGURES, "sim_s", "failed", "fail_reasons", "error"]


def write_table(spec: Spec, rows: list[dict[str, Any]], path: Path) -> None:
    """One row per gyro, ordered by index; an undefined figure is an empty cell."""
    cols = columns(spec)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in sorted(rows, key=lambda r: r["gyro"]):
            w.writerow(["" if r.get(c) is None else _cell(r[c]) for c in cols])


def _cell(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return repr(v)  # shortest exact round trip
    return v


def values(rows: list[dict[str, Any]], name: str) -> np.ndarray:
    return np.array([r[name] for r in rows if r.get(name) is not None], float)


def stats(x: np.ndarray) -> dict[str, Any]:
    if not len(x):
        return {"n": 0}
    p = np.percentile(x, [5, 50, 95])
    return {"n": int(len(x)), "min": float(x.min()), "p5": float(p[0]), "median": float(p[1]),
            "p95": float(p[2]), "max": float(x.max())}


def summary(spec: Spec, rows: list[dict[str, Any]], wall_s: float, workers: int, executor: str,
            run_sim_s: float) -> dict[str, Any]:
    """The campaign's figures over all ``rows``; its speed from the work of this invocation alone
    (``run_sim_s`` simulated seconds in ``wall_s``: a resumed campaign does not count the chunks it found)."""
    failed = sorted((r for r in rows if r["failed"]), key=lambda r: r["gyro"])
    sim = float(sum(r["sim_s"] for r in rows))
    rate = run_sim_s / wall_s if wall_s > 0 and run_sim_s > 0 else None
    return {
        "spec": str(spec.path), "digest": spec.digest(), "gyros": spec.gyros, "seed": spec.seed,
        "vary": {k: {"distribution": d, "arguments": list(a)} for k, (d, a) in spec.vary.items()},
        "fail_limits": spec.fail,
        "figures": {name: {"unit": FIGURES[name][0], **stats(values(rows, name))} for name in FIGURES},
        "failed": len(failed),
        "failures": [{"gyro": r["gyro"], "reasons": r["fail_reasons"], "error": r["error"]}
                     for r in failed[:MAX_LISTED_FAILURES]],
        "errors": sum(r["error"] is not None for r in rows),
        "wall_s": wall_s, "executor": executor, "workers": workers, "sim_s": sim, "run_sim_s": run_sim_s,
        "gyro_s_per_wall_s": rate,
        "gyro_s_per_wall_s_per_worker": rate / workers if rate is not None else None,
    }


def histogram_bins(x: np.ndarray, limits: tuple[float, ...]) -> tuple[np.ndarray | int, bool]:
    """Bins for a histogram of ``x`` drawn with its ``limits``, and whether its axis is logarithmic: positive
    values spanning more than LOG_HISTOGRAM_RANGE with their limits (estimation errors decades below theirs)
    get log-spaced bins, or their bars are too thin to see."""
    n = min(50, max(5, int(math.sqrt(len(x)))))
    lo, hi = float(x.min()), max([float(x.max()), *limits])
    if lo > 0 and hi / lo > LOG_HISTOGRAM_RANGE:
        return np.geomspace(lo, float(x.max()) * (1 + 1e-9), n + 1), True
    return n, False


def plot(spec: Spec, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Histograms of every figure with values (limits dashed), and every figure against every varied key
    (failed gyros in red)."""
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in FIGURES if len(values(rows, n))]
    written = []
    if names:
        cols = min(3, len(names))
        nrow = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(nrow, cols, figsize=(4.2 * cols, 3.2 * nrow), squeeze=False)
        for ax, name in zip(axes.flat, names):
            x = values(rows, name)
            if name == "locked":
                ax.bar(["held lock", "lost lock"], [int(np.sum(x == 1)), int(np.sum(x != 1))],
                       color=["#4477aa", "#cc3311"])
                ax.set_ylabel("gyros")
                continue
            limits = () if name not in spec.fail else (
                (spec.fail[name],) if x.min() >= 0 else (-spec.fail[name], spec.fail[name]))
            bins, log = histogram_bins(x, limits)
            ax.hist(x, bins=bins, color="#4477aa")
            if log:
                ax.set_xscale("log")
            for limit in limits:
                ax.axvline(limit, color="#cc3311", ls="--", lw=1)
            ax.set_xlabel(f"{name} [{FIGURES[name][0]}]")
            ax.set_ylabel("gyros")
        for ax in list(axes.flat)[len(names):]:
            ax.set_visible(False)
        fig.suptitle(f"{spec.path.name}: {len(rows)} gyros, {sum(r['failed'] for r in rows)} failed")
        fig.tight_layout()
        fig.savefig(out / HISTOGRAMS, dpi=110)
        plt.close(fig)
        written.append(out / HISTOGRAMS)
    keys = [k for k in sorted(spec.vary) if all(isinstance(r[k], (int, float)) for r in rows)]
    scatter_names = [n for n in names if n != "locked"]
    if keys and scatter_names:
        fig, axes = plt.subplots(len(scatter_names), len(keys), figsize=(3.4 * len(keys), 2.6 * len(scatter_names)),
                                 squeeze=False)
        bad = np.array([r["failed"] for r in rows])
        for i, name in enumerate(scatter_names):
            y = np.array([np.nan if r.get(name) is None else r[name] for r in rows], float)
            for j, key in enumerate(keys):
                ax = axes[i, j]
                x = np.array([r[key] for r in rows], float)
                ax.scatter(x[~bad], y[~bad], s=6, color="#4477aa", label="passed")
                ax.scatter(x[bad], y[bad], s=8, color="#cc3311", label="failed")
                if spec.vary[key][0] == "loguniform":
                    ax.set_xscale("log")
                    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
                else:
                    ax.locator_params(axis="x", nbins=4)
                ax.tick_params(labelsize=7)
                if i == len(scatter_names) - 1:
                    ax.set_xlabel(key)
                if j == 0:
                    ax.set_ylabel(f"{name}\n[{FIGURES[name][0]}]")
        axes[0, 0].legend(fontsize=7, loc="best")
        fig.tight_layout()
        fig.savefig(out / SCATTER, dpi=100)
        plt.close(fig)
        written.append(out / SCATTER)
    return written
