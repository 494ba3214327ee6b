"""One ``hrg-run loop`` as a user runs it (two processes, the default bus unless told), and the figures of
its ``summary.json`` and ``emulator.json``: per cycle, real-time factors, frames lost, re-sends."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .record import note


def loop(overrides: dict, bus_args: list[str] = (), timeout: float = 1800, prefix: list[str] = (),
         errors: list[str] | None = None) -> dict | None:
    """One hrg-run loop (``prefix``: a command it runs under, e.g. unshare); the summary and the emulator's
    own results (lock is reported, not required: a benchmark's short runs end before the loops settle).
    None if it failed, its last error lines appended to ``errors``."""
    out = Path(tempfile.mkdtemp(prefix="hrg-bench-"))
    try:
        cmd = [*prefix, sys.executable, "-m", "hrg_rig.harness", "loop", "--out", str(out), *bus_args]
        for k, v in {"run.require_lock": False, **overrides}.items():
            cmd += ["--set", f"{k}={json.dumps(v) if isinstance(v, (list, str, bool)) else v}"]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t0
        try:
            s = json.loads((out / "summary.json").read_text())
            e = json.loads((out / "emulator.json").read_text())
        except (OSError, ValueError):
            lines = [ln for ln in p.stderr.strip().splitlines() if ": error: " in ln] or p.stderr.strip().splitlines()[-1:]
            note(f"loop failed (exit {p.returncode}): {lines}")
            if errors is not None:
                errors.append(f"exit {p.returncode}: " + "; ".join(lines))
            return None
        return {"summary": s, "emulator": e, "exit": p.returncode, "process_wall_s": wall}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def frames_lost(s: dict) -> int | None:
    """Frames one node sent that the other never received, from the nodes' counts: the controller stops at
    the first of the emulator's DONE_REPEATS closing status frames, so the others are not counted; and the
    emulator's start-up handshake, pickoff 0 with its status frame sent again until the controller answers,
    may have been sent before the controller (which loads its compiled cycle before it joins the bus) was there
    to receive them: up to 2 frames per ``resent_startup`` (docs/firmware.md, section 4) missing at the
    controller are those, not losses."""
    from hrg_emulator.status import DONE_REPEATS
    e, c = s["frames"]["emulator"], s["frames"]["controller"]
    if not e or not c:
        return None
    to_controller = e["sent"] - (DONE_REPEATS - 1) - c["received"]
    to_controller -= min(max(to_controller, 0), 2 * e.get("resent_startup", 0))
    return to_controller + (c["sent"] - e["received"])


def figures(r: dict) -> dict:
    """A loop's figures: cycles, wall times, per cycle [us], real-time factors, frames lost, re-sends."""
    s, e = r["summary"], r["emulator"]
    cycles = s["cycles"] or 0
    return {"cycles": cycles, "sim_s": s["sim_s"], "harness_wall_s": s["wall_s"], "emulator_wall_s": e["wall_s"],
            "per_cycle_us": e["wall_s"] / cycles * 1e6 if cycles else None,
            "realtime_factor": s["sim_s"] / e["wall_s"] if e["wall_s"] else None,
            "harness_realtime_factor": s["sim_s"] / s["wall_s"] if s["wall_s"] else None,
            "frames_lost": frames_lost(s), "resent": (s["frames"]["emulator"] or {}).get("resent"),
            "frames_emulator": s["frames"]["emulator"], "exit": r["exit"], "channel": s["config"]["bus"].get("channel"),
            "compiled": e.get("compiled")}


UDP_ARGS = ["-i", "udp_multicast"]  # python-can's bus as it ships; hrg-run adds hop_limit=0 and a free port
