"""Real time at 1, 2, 4 kHz, two processes on the default bus: deadline misses (``frames.emulator``'s missing
and late answers, start-up ticks apart) and the answer latency (``summary.json``'s ``latency``,
:mod:`hrg_emulator.stopwatch`)."""

from __future__ import annotations

from .record import emit
from .user_loop import loop


def bench_realtime(a) -> None:
    for hz in (1000, 2000, 4000):
        r = loop({"run.mode": "realtime", "run.cycle_hz": float(hz), "run.duration_s": a.realtime_s})
        if r is None:
            emit("realtime", cycle_hz=hz, status="error")
            continue
        s = r["summary"]
        fe, fc = s["frames"]["emulator"], s["frames"]["controller"] or {}
        cycles = s["cycles"] or 0
        startup = fe.get("startup_unanswered", 0)
        steady = max(cycles - 1 - startup, 0)  # ticks 1..N-1 due a command, after the controller's first answer
        emit("realtime", cycle_hz=hz, duration_s=a.realtime_s, cycles=cycles, startup_unanswered=startup,
             steady_ticks=steady, missing=fe["missing"], late=fe["late"],
             missing_fraction=fe["missing"] / steady if steady else None,
             tx_dropped=fe.get("tx_dropped"), controller_missing=fc.get("missing"), realtime_factor=s["realtime_factor"], exit=r["exit"],
             final_Li=(s.get("final") or {}).get("Li"),
             latency={k: v for k, v in (s.get("latency") or {}).items() if k.endswith("_us") or k == "clock"})
