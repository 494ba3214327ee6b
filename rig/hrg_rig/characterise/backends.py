"""What runs a gyro for a procedure, and the angle readout it gives: the record every figure is read from.

- :class:`KernelBackend`: the reference controller and the emulator's cores compiled together
  (:func:`hrg_rig.kernel.run`): hours of simulated time in minutes; constant input rates only
  (:func:`hrg_rig.kernel.check`); the readout is the controller's ``angle`` (-theta/k) every
  ``run.trace_hz``.
- :class:`BusBackend`: both nodes over the bus (:func:`hrg_rig.pair.run_pair`), with the reference
  controller or any firmware (``--firmware``, supervised as ``hrg-run loop --firmware``); the readout is
  the firmware's own: ``AngleReadout`` of its ``HRG_CTRL_TELEMETRY`` frames (docs/firmware.md, section 1),
  read from the run's bus log, unwrapped, at the cycle of the pickoff each derives from (``Counter``).

Either way the lock verdict is the rig's (:func:`hrg_emulator.verdict.lock_report`, on the plant's truth; E and
Q not judged while the improved estimator's excitation runs, as over the bus).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hrg_controller.config import resolve_controller
from hrg_emulator.config import resolve_emulator
from hrg_emulator.verdict import lock_report
from hrg_node import sizing
from hrg_node.preflight import OutputError
from hrg_node.recording import cycles, read_log
from hrg_node.schedule import schedule_cycle
from hrg_node.scenario import ESTIMATE_KEYS, ScenarioError
from hrg_node.trace import trace_every
from hrg_wire import headroom
from hrg_wire.contract import Contract, ContractError

BUS_LOG = "bus.blf"  # each bus run's log, in its own folder OUT/runs/NAME


class Record(NamedTuple):
    """A run's angle readout: the input angle the gyro reports, against run time."""

    t: np.ndarray      # run time [s] (t = 0 at the cold start)
    angle: np.ndarray  # input-angle readout [rad], continuous
    locked: bool       # the rig's verdict: lock held over the run's last run.lock_window_s
    estimates: dict[str, float] | None = None  # the controller's final estimates (ESTIMATE_KEYS), if it tells
    checks: dict[str, bool] | None = None      # that verdict per variable (E, Q, Li, ...), where known


class KernelBackend:
    """Runs in this process through the compiled campaign kernel (module docstring)."""

    name = "kernel"
    profiles = False   # runs no rate profile (a ramp is skipped)

    def check(self, runs: dict[str, dict[str, Any]]) -> None:
        """Every run's scenario, both sides, the DBC's headroom for it and what the kernel runs.

        :raises ScenarioError: or ContractError, one line naming the run
        """
        from .. import kernel
        contract = Contract.load(None)
        for name, flat in runs.items():
            try:
                emu, ctl = resolve_emulator(flat), resolve_controller(flat)
                headroom.check(contract, sizing.run_values(emu, ctl))
                kernel.check(emu)
            except (ScenarioError, ContractError) as exc:
                raise type(exc)(f"{exc} (run {name})") from None

    def run(self, name: str, flat: dict[str, Any]) -> Record:
        """One run of scenario ``flat`` (``name`` only names it)."""
        from .. import kernel
        emu, ctl = resolve_emulator(flat), resolve_controller(flat)
        r = kernel.run(flat, every=trace_every(emu["run.cycle_hz"], emu["run.trace_hz"]))
        cmd = {"E_cmd": ctl["controller.E_cmd"], "Q_cmd": ctl["controller.Q_cmd"], "theta_cmd_deg": None}
        if ctl["controller.estimator"] == "improved":
            # while the estimator's excitation moves Q on purpose, E and Q are not judged (as the bus's verdict,
            # hrg_emulator.verdict.judge): a window kept open to the end (thermal tracking) leaves Li judged
            hz = emu["run.cycle_hz"]
            cmd["excited_s"] = [schedule_cycle(ctl["controller.startup_s"], x, hz) / hz
                                for x in ctl["controller.improved_window_s"]]
        lock = lock_report(r.emulator, cmd, {}, {**emu, "run.mode": "lockstep"})
        wc, ws, tc, ts, d, n = r.state.p_hat
        est = dict(zip(ESTIMATE_KEYS, (wc, ws, tc, ts, d, n / (2 * math.pi))))
        return Record(r.controller["t"], r.controller["angle"], bool(lock["locked"]),
                      {k: float(v) for k, v in est.items()}, _checks(lock))


class BusBackend:
    """Runs both nodes over the bus, one run at a time, each in ``out/runs/NAME`` with its bus log."""

    name = "bus"
    profiles = True

    def __init__(self, out: Path, bus_ns: argparse.Namespace, firmware: list[str] | None):
        self.out, self.ns, self.firmware = out / "runs", bus_ns, firmware

    def check(self, runs: dict[str, dict[str, Any]]) -> None:
        """Every run as ``hrg-run paper`` checks its runs (:func:`hrg_rig.pair.validate_runs`)."""
        from ..pair import validate_runs
        validate_runs(runs, self.ns, None, out=self.out, log=BUS_LOG, run_dirs=True)

    def run(self, name: str, flat: dict[str, Any]) -> Record:
        from ..pair import run_pair
        folder = self.out / name
        code, summary = run_pair(flat, folder, self.ns, log=BUS_LOG, quiet=True, plot=False, firmware=self.firmware)
        if summary is None:
            raise OutputError(f"run {name}: ended with exit code {code} before its results ({folder})")
        hz = resolve_emulator(flat)["run.cycle_hz"]
        t, angle = telemetry_angle(read_log(folder / BUS_LOG), Contract.load(None), hz)
        if not len(t):
            raise OutputError(f"run {name}: the firmware sent no HRG_CTRL_TELEMETRY frame with a right CRC "
                              f"({folder / BUS_LOG}); its angle readout is what the procedures read")
        lock = summary.get("lock") or {}
        return Record(t, angle, bool(lock.get("locked")), controller_estimates(folder), _checks(lock))


def _checks(lock: dict[str, Any]) -> dict[str, bool]:
    """The lock verdict's checks per variable (:func:`hrg_emulator.verdict.lock_report`), the booleans."""
    return {k: v for k, v in (lock.get("checks") or {}).items() if isinstance(v, bool)}


def controller_estimates(folder: Path) -> dict[str, float] | None:
    """The reference controller's final estimates of a bus run (its ``controller.json``); None for a firmware
    (whose results the rig does not read) or a controller without them."""
    try:
        est = json.loads((folder / "controller.json").read_text()).get("estimates")
    except (OSError, ValueError):
        return None
    return {k: float(est[k]) for k in ESTIMATE_KEYS} if isinstance(est, dict) else None


def telemetry_angle(frames: list, contract: Contract, cycle_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The firmware's angle readout from a bus log: each ``HRG_CTRL_TELEMETRY`` frame with a right CRC, once
    per ``Counter``, at that pickoff's cycle time, ``AngleReadout`` unwrapped (it is sent modulo 360 deg).

    :param frames: the log's frames (:func:`hrg_node.recording.read_log`)
    :param contract: the DBC contract
    :param cycle_hz: the run's control rate [Hz]
    :returns: times [s] and the readout [rad], in cycle order
    """
    tel = contract.telemetry
    nonce = cycles(frames, contract).nonce
    seen: dict[int, float] = {}
    for msg in frames:
        if (msg.arbitration_id != tel.frame_id or msg.is_error_frame or msg.is_remote_frame
                or len(msg.data) != tel.message.length or not tel.crc_ok(msg.data, nonce)):
            continue
        v = tel.decode(msg)
        seen.setdefault(int(v["Counter"]), float(v["AngleReadout"]))
    ks = np.array(sorted(seen), float)
    deg = np.unwrap(np.array([seen[int(k)] for k in ks], float), period=360.0)
    return ks / cycle_hz, np.radians(deg) if len(deg) else np.zeros(0)


def angle_rate(rec: Record, window: tuple[float, float]) -> float:
    """The mean rate of the readout over ``window`` (run time [s]): the slope of a line fitted to the
    readout there [rad/s]; NaN with fewer than 2 samples in it."""
    inside = (rec.t >= window[0]) & (rec.t <= window[1])
    if inside.sum() < 2:
        return math.nan
    t = rec.t[inside]
    return float(np.polyfit(t - t[0], rec.angle[inside] - rec.angle[inside][0], 1)[0])
