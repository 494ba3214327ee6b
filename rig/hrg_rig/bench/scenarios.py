"""Whole scenarios as a user runs them, start-up included: the default loop (``hrg-run loop``, 120 s
simulated), on the host and inside a network namespace without interfaces (``unshare -rn``), and the
paper observer scenario."""

from __future__ import annotations

import shutil
import subprocess

from .goals import CYCLE_HZ, GOALS, PAPER_OBSERVER
from .record import emit, med
from .user_loop import figures, loop


def bench_default(a) -> None:
    """The default loop (``hrg-run loop``: the default scenario, 120 s of simulated time) as a user runs it:
    wall time including process start-up, and the same inside a network namespace without interfaces
    (``a.repeat_default`` runs each, the median run's figures)."""
    for label, prefix in (("host", []), ("unshare -rn", ["unshare", "-rn"])):
        if prefix and (shutil.which("unshare") is None
                       or subprocess.run([*prefix, "true"], capture_output=True).returncode != 0):
            emit("default_loop", where=label, status="skipped", reason="no unprivileged network namespaces here")
            continue
        walls, errors = [], []
        for _ in range(a.repeat_default):
            r = loop({"run.duration_s": a.default_s}, prefix=prefix, errors=errors)
            if r is None:
                emit("default_loop", where=label, status="error", error=errors[-1] if errors else None)
                break
            walls.append((r["summary"]["wall_s"], {**figures(r), "locked": r["summary"]["lock"]["locked"]},
                          r["exit"]))
        if not walls:
            continue
        wall = med([w for w, _, _ in walls])
        f = min(walls, key=lambda w: abs(w[0] - wall))[1]
        factor = a.default_s / wall
        emit("default_loop", where=label, sim_s=a.default_s, harness_wall_s=wall, runs_wall_s=[round(w, 2) for w, _, _ in walls],
             harness_realtime_factor=factor, per_cycle_us=f["per_cycle_us"], realtime_factor=f["realtime_factor"],
             exits=[x for _, _, x in walls], locked=[f["locked"] for _, f, _ in walls],
             complete=all(f["cycles"] == round(a.default_s * CYCLE_HZ) for _, f, _ in walls),
             goal=GOALS["default_realtime"], meets_goal=factor >= GOALS["default_realtime"])


def bench_paper(a) -> None:
    flat = dict(PAPER_OBSERVER, **{"run.duration_s": a.paper_s})
    errors: list[str] = []
    r = loop(flat, errors=errors)
    if r is None:
        emit("paper_observer", scenario=flat, status="error", error=errors[-1] if errors else None)
        return
    f = figures(r)
    emit("paper_observer", scenario=flat, per_cycle_us=f["per_cycle_us"], realtime_factor=f["realtime_factor"],
         harness_wall_s=f["harness_wall_s"], harness_realtime_factor=f["harness_realtime_factor"],
         emulator_wall_s=f["emulator_wall_s"], goal=GOALS["paper_realtime"],
         meets_goal=(f["harness_realtime_factor"] or 0) >= GOALS["paper_realtime"], exit=f["exit"])
