"""pytest plugin ``hrg_hil`` (entry point ``pytest11``): test your own controller firmware against the
emulated gyro electronics, in your own test suite.

Installed with hrg-hil, it gives every pytest run the fixture :func:`hrg_rig`, a factory: each call starts
``hrg-emulator`` as its own process with a scenario, on a bus of its own (by default the embedded
``localbus`` on a channel of its own, so tests run in parallel without hearing each other), logging every frame to ``bus.blf``, and returns a :class:`Rig` that hands your test the bus options
to start the firmware with and, when the run is over, the emulator's results::

    def test_my_firmware_locks(hrg_rig):
        rig = hrg_rig({"run.duration_s": 30, "plant.split_hz": 0.5})
        fw = subprocess.Popen(["./my_firmware", *rig.cli_args()])      # or can.Bus(**rig.bus_config)
        res = rig.wait(timeout=600)
        fw.wait(timeout=30)
        assert res.error is None
        assert res.locked(E_cmd=0.1, Q_cmd=0.01, theta_cmd_deg=0.0, window_s=5.0), res.lock_reason
        assert res.frames["e2e"]["HRG_FORCER"]["error"] == 0
        assert res.final["E"] == pytest.approx(0.1, rel=5e-3)

Beyond ``cantools.tester.Tester``: a plant behind the bus (the physics answers the firmware's commands),
every frame time-stamped in the log (``res.log``, any python-can format by its suffix), the plant's truth
and the applied commands as traces (``res.trace["E"]``, ``["t"]``, ``["Fxc"]`` ...), the emulator's counts
of everything it rejected (E2E status, kind), scripted faults (``faults.inject``) with their events, and
the lock criterion of ``hrg-run`` with its tolerances.

Bus options for the whole session: ``pytest --hrg-interface socketcan --hrg-channel vcan0`` (or
``--hrg-bus-kwargs key=value ...``); a test may also pass ``bus=`` to the factory.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hrg_node import scenario
from hrg_node.bus import EMBEDDED_INTERFACE, SAFE_HOP_LIMIT, UDP_MULTICAST, free_udp_port, run_channel

from .verdict import lock_report


def pytest_addoption(parser) -> None:
    group = parser.getgroup("hrg_hil", "hrg-hil: the emulated HRG electronics (fixture hrg_rig)")
    group.addoption("--hrg-interface", default=None, help="python-can interface for hrg_rig (default: "
                    "localbus, a channel of its own per rig)")
    group.addoption("--hrg-channel", default=None, help="python-can channel for hrg_rig")
    group.addoption("--hrg-bus-kwargs", nargs="*", default=[], metavar="KEY=VALUE",
                    help="further python-can bus keyword arguments for hrg_rig")


@dataclass
class Results:
    """What the emulator saw and did in one run (its ``emulator.json``, traces and bus log)."""

    raw: dict[str, Any]
    trace: dict[str, np.ndarray]
    log: Path
    exit_code: int
    stderr: str
    _lock: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def error(self) -> str | None:
        """The emulator's error (a silent firmware, the safe state), or None."""
        return self.raw.get("error")

    @property
    def final(self) -> dict[str, float]:
        """The plant's final E, Q, Li, theta_deg, dphi_deg (truth, not what the firmware measured)."""
        return self.raw["final"]

    @property
    def frames(self) -> dict[str, Any]:
        """Counts by kind and E2E status (docs/firmware.md, section 6), ``frames["e2e"][message][status]``."""
        return self.raw["frames"]

    @property
    def faults(self) -> dict[str, Any]:
        """The scripted faults with their counts, and every injected event."""
        return self.raw["faults"]

    def locked(self, E_cmd: float, Q_cmd: float, theta_cmd_deg: float | None = None, window_s: float = 10.0,
               max_late_fraction: float = 0.01) -> bool:
        """The lock criterion of ``hrg-run`` (README, "Lock") against the firmware's commands: over the last
        ``window_s`` of the run E, Q, Li (and theta, if given) within the tolerances at every sample."""
        cfg = {**self.raw["config"], "run.lock_window_s": window_s, "run.max_late_fraction": max_late_fraction}
        self._lock = lock_report(self.trace, {"E_cmd": E_cmd, "Q_cmd": Q_cmd, "theta_cmd_deg": theta_cmd_deg},
                                 self.raw, cfg)
        return self._lock["locked"]

    @property
    def lock_reason(self) -> str | None:
        """Why the last :meth:`locked` said no."""
        return self._lock.get("reason")


class Rig:
    """One emulator process on its own bus; :meth:`wait` for its results."""

    def __init__(self, sets: dict[str, Any], folder: Path, bus: dict[str, Any], dbc: str | None = None):
        self.folder = folder
        self.bus_config = dict(bus)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "scenario.toml").write_text(scenario.to_toml(sets))
        cmd = [sys.executable, "-m", "hrg_emulator.cli", "--scenario", str(folder / "scenario.toml"),
               "--results", str(folder / "emulator.json"), "--trace", str(folder / "emulator_trace.npz"),
               "--log", str(folder / "bus.blf"), "--quiet", *self.cli_args()]
        if dbc:
            cmd += ["--dbc", str(dbc)]
        check = subprocess.run([*cmd, "--check"], capture_output=True, text=True)
        if check.returncode != 0:
            raise pytest.UsageError(check.stderr.strip() or f"hrg-emulator --check exited {check.returncode}")
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self._results: Results | None = None

    def cli_args(self) -> list[str]:
        """The bus as python-can's command-line options (``-i``, ``-c``, ``--bus-kwargs``), for any program
        built on ``can.cli`` (hrg-controller, ``python -m can.logger``, cantools monitor)."""
        cfg = dict(self.bus_config)
        out = ["--interface", str(cfg.pop("interface"))]
        if "channel" in cfg:
            out += ["--channel", str(cfg.pop("channel"))]
        if cfg.pop("fd", False):
            out.append("--fd")
        if cfg:
            out += ["--bus-kwargs", *(f"{k}={v}" for k, v in cfg.items())]
        return out

    def wait(self, timeout: float = 600.0) -> Results:
        """Wait for the emulator to end its run; its results."""
        if self._results is None:
            try:
                _, err = self._proc.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.stop()
                raise
            results = self.folder / "emulator.json"
            if not results.exists():
                raise RuntimeError(f"hrg-emulator exited with {self._proc.returncode} and wrote no results: "
                                   f"{err.strip()[-2000:]}")
            raw = json.loads(results.read_text())
            trace_file = self.folder / "emulator_trace.npz"
            trace = dict(np.load(trace_file)) if trace_file.exists() else {}
            self._results = Results(raw, trace, self.folder / "bus.blf", self._proc.returncode, err)
        return self._results

    def properties(self) -> list[tuple[str, Any]]:
        """The run for a JUnit report: folder, and once :meth:`wait` returned the emulator's exit code, error,
        cycles and the hrg-hil version and git commit it ran (its results' ``provenance``)."""
        out: list[tuple[str, Any]] = [("folder", str(self.folder))]
        if self._results is not None:
            r = self._results
            prov = r.raw.get("provenance", {})
            out += [("exit_code", r.exit_code), ("error", r.error), ("cycles", r.raw.get("cycles")),
                    ("version", prov.get("version")), ("git_commit", prov.get("git_commit"))]
        return out

    def stop(self) -> None:
        """End the emulator now (its results are written, marked interrupted)."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def _session_bus(config) -> dict[str, Any] | None:
    interface = config.getoption("--hrg-interface")
    if interface is None:
        return None
    bus: dict[str, Any] = {"interface": interface, "fd": True}
    if config.getoption("--hrg-channel"):
        bus["channel"] = config.getoption("--hrg-channel")
    for item in config.getoption("--hrg-bus-kwargs"):
        key, sep, value = item.partition("=")
        if not sep:
            raise pytest.UsageError(f"--hrg-bus-kwargs {item!r}: expected key=value")
        bus[key] = value
    if interface == UDP_MULTICAST:
        bus.setdefault("hop_limit", SAFE_HOP_LIMIT)
    return bus


@pytest.fixture
def hrg_rig(request, tmp_path, record_property):
    """Factory fixture: ``hrg_rig(scenario_keys: dict = {}, bus: dict | None = None, dbc=None) -> Rig``.

    Each rig is an hrg-emulator process on a bus of its own, in a folder of its own under ``tmp_path``;
    rigs still running at the end of the test are stopped.  Each rig's :meth:`Rig.properties` are recorded
    (pytest's ``record_property``) as ``hrg_rig0.exit_code`` ...: ``pytest --junitxml`` carries them."""
    rigs: list[Rig] = []

    def make(sets: dict[str, Any] | None = None, bus: dict[str, Any] | None = None, dbc: str | None = None) -> Rig:
        bus = bus or _session_bus(request.config)
        if bus is None:
            bus = {"interface": EMBEDDED_INTERFACE, "fd": True}
        if bus.get("interface") == EMBEDDED_INTERFACE and "channel" not in bus:
            bus = {**bus, "channel": run_channel()}
        elif bus.get("interface") == UDP_MULTICAST and "port" not in bus:
            bus = {**bus, "port": free_udp_port()}
        rig = Rig(dict(sets or {}), tmp_path / f"rig{len(rigs)}", bus, dbc)
        rigs.append(rig)
        return rig

    yield make
    for i, rig in enumerate(rigs):
        rig.stop()
        for name, value in rig.properties():
            record_property(f"hrg_rig{i}.{name}", value)
