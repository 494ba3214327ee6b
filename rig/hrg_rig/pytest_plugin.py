"""pytest plugin ``hrg_hil`` (entry point ``pytest11``): test your own controller firmware against the
emulated gyro electronics, in your own test suite.

Installed with hrg-hil, it gives every pytest run the fixture :func:`hrg_rig`, a factory: each call starts
``hrg-emulator`` as its own process with a scenario, on a bus of its own (by default the embedded
``localbus`` on a channel of its own, so tests run in parallel without hearing each other), logging every
frame to ``bus.blf``, and returns a :class:`Rig`.  ``rig.start_firmware(cmd)`` starts your firmware with the
bus options appended, supervised as ``hrg-run`` supervises it (:mod:`hrg_rig.firmware`: its output in
the rig's ``firmware.log`` and in the test's report, a firmware that exits ends the run at once and is
``res.error``, stopped at the end); or start it yourself with ``rig.cli_args()`` / ``can.Bus(**rig.bus_config)``.
When the run is over, :meth:`Rig.wait` gives the emulator's results (README, "Testing your firmware in your own
pytest suite", has the example, run as written by ``tests/test_pytest_plugin.py``).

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
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hrg_emulator.verdict import lock_report
from hrg_node import scenario
from hrg_node.bus import EMBEDDED_INTERFACE, SAFE_HOP_LIMIT, UDP_MULTICAST, free_udp_port, run_channel
from hrg_node.cli import scenario_argv
from hrg_node.preflight import OutputError

from .firmware import Firmware, follow, split_command


def pytest_addoption(parser) -> None:
    """The plugin's options: the bus of every rig (``--hrg-interface``, ``--hrg-channel``, ``--hrg-bus-kwargs``).

    :param parser: pytest's option parser
    """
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
    firmware: dict[str, Any] | None = None
    _lock: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def error(self) -> str | None:
        """What went wrong, or None: the firmware's failure (:meth:`Rig.start_firmware`: it exited during the
        run, its last lines in the test's report), else the emulator's error (a silent firmware, the safe
        state)."""
        return (self.firmware or {}).get("failure") or self.raw.get("error")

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
        """The lock criterion of ``hrg-run`` (README, "Lock") against the firmware's commands.

        Over the last ``window_s`` of the run E, Q, Li (and theta, if given) within the tolerances at every sample;
        in real time also at most ``max_late_fraction`` of the cycles without an answer by their tick.

        :param E_cmd: the energy command
        :param Q_cmd: the quadrature command
        :param theta_cmd_deg: the pattern angle command [deg], or None: theta not judged
        :param window_s: the window at the end of the run [s]
        :param max_late_fraction: the largest share of cycles without an answer by their tick (real time)
        :returns: True if locked (:attr:`lock_reason` says why not)
        """
        cfg = {**self.raw["config"], "run.lock_window_s": window_s, "run.max_late_fraction": max_late_fraction}
        self._lock = lock_report(self.trace, {"E_cmd": E_cmd, "Q_cmd": Q_cmd, "theta_cmd_deg": theta_cmd_deg},
                                 self.raw, cfg)
        return self._lock["locked"]

    @property
    def lock_reason(self) -> str | None:
        """Why the last :meth:`locked` said no."""
        return self._lock.get("reason")


class Rig:
    """One emulator process on its own bus; :meth:`wait` for its results.

    :param sets: the scenario keys of the run
    :param folder: the rig's folder (scenario, results, traces, bus log, the firmware's log)
    :param bus: the bus's python-can configuration
    :param dbc: the DBC contract (default: the bundled hrg.dbc)
    """

    def __init__(self, sets: dict[str, Any], folder: Path, bus: dict[str, Any], dbc: str | None = None):
        self.folder = folder
        self.bus_config = dict(bus)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "scenario.toml").write_text(scenario.to_toml(sets))
        cmd = [sys.executable, "-m", "hrg_emulator", *scenario_argv(folder / "scenario.toml", dbc),
               "--results", str(folder / "emulator.json"), "--trace", str(folder / "emulator_trace.npz"),
               "--log", str(folder / "bus.blf"), "--quiet", *self.cli_args()]
        check = subprocess.run([*cmd, "--check"], capture_output=True, text=True)
        if check.returncode != 0:
            raise pytest.UsageError(check.stderr.strip() or f"hrg-emulator --check exited {check.returncode}")
        with open(folder / "emulator.log", "wb") as err:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        self.firmware: Firmware | None = None
        self._results: Results | None = None

    def start_firmware(self, cmd: str | list[str]) -> Firmware:
        """Start the firmware with the rig's bus options appended (:meth:`cli_args`), supervised.

        Supervised by :mod:`hrg_rig.firmware`: its output in ``firmware.log`` in the rig's folder and in the test's
        report; if it exits during the run the run ends at once and ``res.error`` says so; still running after the
        run it is stopped (SIGTERM after 5 s).  A program that is not there or not executable fails the test at once.

        :param cmd: a command line, or its words
        :returns: the firmware
        :raises RuntimeError: if the rig has a firmware already
        """
        if self.firmware is not None:
            raise RuntimeError("this rig has a firmware already")
        try:
            words = split_command(cmd, "firmware")
        except OutputError as exc:  # one line in the report, not a traceback
            raise pytest.fail.Exception(str(exc), pytrace=False) from None
        self.firmware = Firmware(words, self.cli_args(), self.folder / "firmware.log")
        self.firmware.start()
        return self.firmware

    def cli_args(self) -> list[str]:
        """The bus as python-can's command-line options, for any program built on ``can.cli``.

        hrg-controller, ``python -m can.logger``, cantools monitor.

        :returns: ``-i``, ``-c``, ``--bus-kwargs`` and their values
        """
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
        """Wait for the emulator to end its run (and stop the firmware :meth:`start_firmware` started).

        :param timeout: the longest wait [s]
        :returns: its results
        :raises subprocess.TimeoutExpired: after ``timeout`` (the emulator and the firmware stopped)
        :raises KeyboardInterrupt: on an interrupt (both stopped)
        :raises RuntimeError: if the emulator wrote no results
        """
        if self._results is None:
            interrupted = threading.Event()
            try:
                follow(self._proc, self.firmware, interrupted, timeout)
            except subprocess.TimeoutExpired:
                self.stop()
                raise
            if interrupted.is_set():  # Ctrl-C: both stopped, the test session ends as pytest ends it
                self.stop()
                raise KeyboardInterrupt(getattr(interrupted, "reason", "SIGINT"))
            if self.firmware is not None:
                self.firmware.stop()
            err = (self.folder / "emulator.log").read_text(errors="replace")
            results = self.folder / "emulator.json"
            if not results.exists():
                raise RuntimeError(f"hrg-emulator exited with {self._proc.returncode} and wrote no results: "
                                   f"{err.strip()[-2000:]}")
            raw = json.loads(results.read_text())
            trace_file = self.folder / "emulator_trace.npz"
            trace = dict(np.load(trace_file)) if trace_file.exists() else {}
            self._results = Results(raw, trace, self.folder / "bus.blf", self._proc.returncode, err,
                                    self.firmware.status() if self.firmware is not None else None)
        return self._results

    def properties(self) -> list[tuple[str, Any]]:
        """The run for a JUnit report.

        :returns: (name, value) pairs: folder, and once :meth:`wait` returned the emulator's exit code, error,
            cycles and the hrg-hil version and git commit it ran (its results' ``provenance``)
        """
        out: list[tuple[str, Any]] = [("folder", str(self.folder))]
        if self._results is not None:
            r = self._results
            prov = r.raw.get("provenance", {})
            out += [("exit_code", r.exit_code), ("error", r.error), ("cycles", r.raw.get("cycles")),
                    ("version", prov.get("version")), ("git_commit", prov.get("git_commit"))]
        return out

    def stop(self) -> None:
        """End the emulator now (its results are written, marked interrupted), and the firmware."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self.firmware is not None:
            self.firmware.terminate()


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
    rigs (and their firmware) still running at the end of the test are stopped.  Each rig's
    :meth:`Rig.properties` are recorded (pytest's ``record_property``) as ``hrg_rig0.exit_code`` ...:
    ``pytest --junitxml`` carries them.

    :param request: pytest's request (the plugin's options, the test's stash)
    :param tmp_path: the test's folder
    :param record_property: pytest's fixture
    :returns: (yields) the factory
    """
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

    request.node.stash[RIGS] = rigs
    yield make
    for i, rig in enumerate(rigs):
        rig.stop()
        for name, value in rig.properties():
            record_property(f"hrg_rig{i}.{name}", value)


RIGS = pytest.StashKey[list]()
REPORT_LINES = 200


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """The output of every firmware a rig started as a section of the test's report.

    Its ``firmware.log``, last lines: shown with a failure (and with ``pytest -rA``).

    :param item: the test
    :param call: the phase's call info (only ``call`` adds the sections)
    """
    outcome = yield
    if call.when != "call":
        return
    report = outcome.get_result()
    for i, rig in enumerate(item.stash.get(RIGS, [])):
        if rig.firmware is not None:
            lines = rig.firmware.tail(REPORT_LINES)
            report.sections.append((f"hrg_rig firmware rig{i} ({rig.firmware.log}, {rig.firmware.describe_exit()})",
                                    "\n".join(lines) or "(no output)"))
