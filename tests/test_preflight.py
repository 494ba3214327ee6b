"""Issue #8: every bad input is caught before a node starts: one ``prog: error: ...`` line, exit 2, fast.

Each row of the issue's table is a case here, run through the real console entry point in a subprocess.
The real assertions are behaviour: exit code 2, exactly one stderr line naming the key or option, no
traceback, and nothing written (no output folder, no results) -- i.e. no node ran.  The issue's goal is
< 2 s per case; the measured time is printed (``pytest -s``) and only a generous bound (SLOW_S) is
asserted, so that a loaded machine does not make the suite flaky while a run that did start a node
(>= 5 s silence timeouts, full runs) still fails.
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

import pytest

import subprocess
import sys

from test_cli import BUNDLED_DBC, CONTROLLER, EMULATOR, HARNESS, _env, assert_input_error, bus_kwargs, run  # noqa: F401 (fixture)
from hrg_node.sizing import run_values

# What a program prints once a run starts: hrg-run its plan ("hrg-run: 1 s at 2000 Hz, lockstep, bus ..."), a node
# its bus ("hrg-emulator: bus ..."); a refusal before the run prints neither.
RUN_STARTED = re.compile(r"^(hrg-run: \S+ s at \S+ Hz, .*\bbus |hrg-(emulator|controller): bus )", re.MULTILINE)


def timed(module: str, args: list[str], cwd: Path, env: dict | None = None) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``module`` (a hang: TimeoutExpired after 60 s); (the process, its wall time, printed for information).

    :raises AssertionError: when a run started (a node or hrg-run said its bus) before the input was refused.
    """
    t0 = time.monotonic()
    if env is None:
        proc = run(module, args, cwd)
    else:
        proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True,
                              text=True, timeout=60)
    elapsed = time.monotonic() - t0
    print(f"{module} {' '.join(args)}: exit {proc.returncode} in {elapsed:.2f} s")
    started = RUN_STARTED.search(proc.stderr)
    assert started is None, f"a run started before the check: {started.group(0)!r}\n{proc.stderr}"
    return proc, elapsed


def listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def assert_nothing_written(folder: Path, before: set[str]) -> None:
    after = listing(folder)
    assert after == before, f"files written by a refused run: {sorted(after - before)}"


# -- output paths ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("out, names", [
    ("afile", ["--out", "afile", "not a folder"]),
    ("/proc/x", ["--out", "/proc/x", "/proc"]),
    ("afile/sub", ["--out", "afile/sub", "not a folder"]),
], ids=["existing-file", "under-proc", "under-a-file"])
def test_loop_out_unwritable(out, names, tmp_path):
    (tmp_path / "afile").write_text("keep me\n")
    before = listing(tmp_path)
    proc, _ = timed(HARNESS[0], ["loop", "--out", out], tmp_path)
    assert_input_error(proc, HARNESS[1], *names)
    assert_nothing_written(tmp_path, before)
    assert (tmp_path / "afile").read_text() == "keep me\n"


@pytest.mark.parametrize("program, option, name", [
    (EMULATOR, "--results", "e.json"), (EMULATOR, "--trace", "e.npz"),
    (CONTROLLER, "--results", "c.json"), (CONTROLLER, "--trace", "c.npz"),
], ids=["emu-results", "emu-trace", "ctl-results", "ctl-trace"])
def test_node_output_unwritable_refused_before_the_run(program, option, name, tmp_path, bus_kwargs):
    module, prog = program
    proc, _ = timed(module, [option, f"/proc/x/{name}", *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, option, f"/proc/x/{name}")
    assert_nothing_written(tmp_path, set())


def test_node_results_is_a_folder(tmp_path, bus_kwargs):
    (tmp_path / "d").mkdir()
    proc, _ = timed(EMULATOR[0], ["--results", "d", *bus_kwargs], tmp_path)
    assert_input_error(proc, EMULATOR[1], "--results", "folder")


# -- paper: every run's keys before the first run -------------------------------------------------------
@pytest.mark.parametrize("args, names", [
    (["--set", "controller.Q_cmd=abc"], ["controller.Q_cmd", "abc"]),
    (["--set", "controller.foo=1"], ["controller.foo", "unknown key"]),
    (["--set", "controller.E_cmd=0"], ["controller.E_cmd"]),
    (["--log", "bus.xyz"], ["--log", "bus.xyz"]),
    (["--set", "plant.omega_hz=1e-300"], ["plant.omega_hz"]),
    (["-i", "udp_multicast", "--bus-kwargs", "port=abc"], ["port", "abc"]),
    (["-c", "no/slash"], ["no/slash", "channel"]),
], ids=["Q_cmd-abc", "unknown-controller-key", "E_cmd-zero", "log-format", "omega-tiny", "port-abc",
        "localbus-channel"])
def test_paper_refuses_before_any_run(args, names, tmp_path):
    out = tmp_path / "paper"
    proc, _ = timed(HARNESS[0], ["paper", "--out", str(out), *args], tmp_path)
    assert_input_error(proc, HARNESS[1], *names)
    assert not out.exists(), "a run folder was made for a refused paper run"


# -- bus options ----------------------------------------------------------------------------------------
UDP = ["-i", "udp_multicast"]


@pytest.mark.parametrize("args, names", [
    ([*UDP, "--bus-kwargs", "port=abc"], ["port", "abc"]),
    ([*UDP, "--bus-kwargs", "port=-5"], ["port", "-5", "1..65534"]),
    ([*UDP, "--bus-kwargs", "port=70000"], ["port", "70000", "1..65534"]),
    ([*UDP, "--bus-kwargs", "hop_limit=abc"], ["hop_limit", "abc"]),
    ([*UDP, "--bus-kwargs", "hop_limit=300"], ["hop_limit", "300", "0..255"]),
    ([*UDP, "--bus-kwargs", "bogus=1"], ["bogus", "known:", "port", "hop_limit"]),
    ([*UDP, "-c", "10.0.0.1"], ["10.0.0.1", "multicast"]),
    (["-i", "socketcan", "-c", "nosuchcan0"], ["nosuchcan0", "CAN network interface"]),
    (["-i", "socketcan", "-c", "vcan0"], ["vcan0", "CAN network interface"]),
    # the embedded localbus: a udp_multicast key is unknown there, the known ones are listed
    (["--bus-kwargs", "port=47000"], ["port", "localbus", "known:", "send_timeout", "receive_own_messages"]),
    (["--bus-kwargs", "send_timeout=abc"], ["send_timeout", "abc"]),
    (["--bus-kwargs", "send_timeout=-1"], ["send_timeout", "-1", ">= 0"]),
    (["--bus-kwargs", "receive_own_messages=maybe"], ["receive_own_messages", "maybe"]),
    (["--bus-kwargs", "poll_us=5000000"], ["poll_us", "5000000", "within 0..1e+06"]),
    (["-c", "has space"], ["has space", "channel", "64 characters"]),
    (["-c", "a/b"], ["a/b", "channel"]),
    (["-c", "x" * 65], ["x" * 65, "channel"]),
], ids=["port-abc", "port-negative", "port-70000", "hop-limit-abc", "hop-limit-300", "unknown-key",
        "udp-not-multicast", "socketcan-missing", "socketcan-vcan0-absent", "localbus-udp-key",
        "localbus-send-timeout-abc", "localbus-send-timeout-negative", "localbus-bool", "localbus-poll-us",
        "localbus-channel-space",
        "localbus-channel-slash", "localbus-channel-long"])
def test_loop_bad_bus_option(args, names, tmp_path):
    if "vcan0" in args and Path("/sys/class/net/vcan0").exists():
        pytest.skip("this host has a vcan0")
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--out", str(out), *args], tmp_path)
    assert_input_error(proc, HARNESS[1], *names)
    assert not out.exists()


def test_loop_hardware_interface_without_driver(tmp_path):
    """A real interface whose driver is missing (slcan needs pyserial) is opened once by the harness
    before the nodes start: one line, python-can's import warnings kept off the terminal."""
    import importlib.util
    if importlib.util.find_spec("serial") is not None:
        pytest.skip("pyserial is installed here")
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "-i", "slcan", "-c", "/dev/nosuchtty", "--out", str(out)], tmp_path)
    assert_input_error(proc, HARNESS[1], "slcan", "serial")
    assert not out.exists()


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_node_bad_bus_option(program, tmp_path):
    module, prog = program
    proc, _ = timed(module, ["-i", "udp_multicast", "--bus-kwargs", "port=70000"], tmp_path)
    assert_input_error(proc, prog, "port", "70000")
    proc, _ = timed(module, ["-c", "bad channel"], tmp_path)
    assert_input_error(proc, prog, "bad channel", "channel")


def test_loop_log_is_a_folder(tmp_path):
    (tmp_path / "logs").mkdir()
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--out", str(out), "--log", str(tmp_path / "logs")], tmp_path)
    assert_input_error(proc, HARNESS[1], "--log", "folder")
    assert not out.exists()


def test_virtual_refused_from_environment(tmp_path):
    env = {**_env(), "CAN_INTERFACE": "virtual"}
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--out", str(out)], tmp_path, env=env)
    assert_input_error(proc, HARNESS[1], "virtual", "process")
    assert not out.exists()


def test_virtual_refused_from_config_file(tmp_path):
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = x\n")
    env = {**_env(), "HOME": str(tmp_path)}
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--out", str(out)], tmp_path, env=env)
    assert_input_error(proc, HARNESS[1], "virtual", "process")
    assert not out.exists()


# -- DBC against the scenario ---------------------------------------------------------------------------
def _set_signal(message: str, signal: str, length: int | None = None, scale: str | None = None,
                rng: str | None = None):
    """A DBC edit: in ``message``, give ``signal`` a new bit length, scale and/or [min|max] (its start bit
    and everything else as the bundled DBC has them, whatever its layout)."""
    def edit(text: str) -> str:
        head, sep, rest = text.partition(f" {message}:")
        assert sep, message
        pattern = re.compile(rf"( SG_ {signal} : \d+\|)(\d+)(@1[+-] \()([^,]+)(,[^)]*\) \[)([^\]]*)(\])")
        new, n = pattern.subn(lambda m: (m.group(1) + (str(length) if length else m.group(2)) + m.group(3)
                                         + (scale or m.group(4)) + m.group(5) + (rng or m.group(6)) + m.group(7)),
                              rest, count=1)
        assert n == 1, f"{message}.{signal} not found"
        return head + sep + new
    return edit


DBC_EDITS = {
    "counter-4-bits": (_set_signal("HRG_PICKOFF", "Counter", length=4, rng="0|15"),
                       ["HRG_PICKOFF.Counter", "4 bits", "CounterEcho", "32"]),
    "fxc-3.28": (_set_signal("HRG_FORCER", "Fxc", rng="-3.28|3.28"), ["HRG_FORCER.Fxc", "3.28", "electronics.force_limit"]),
    "cx-1.28e-7": (_set_signal("HRG_PICKOFF", "Cx", rng="-1.28e-07|1.28e-07"), ["HRG_PICKOFF.Cx", "1.28e-07", "E_cmd"]),
    "cx-coarse-step": (_set_signal("HRG_PICKOFF", "Cx", scale="0.01"), ["HRG_PICKOFF.Cx", "step", "0.01"]),
}


def _edited_dbc(tmp_path: Path, case: str) -> Path:
    edit, _ = DBC_EDITS[case]
    text = BUNDLED_DBC.read_text()
    path = tmp_path / f"{case}.dbc"
    path.write_text(edit(text))
    assert path.read_text() != text
    return path


@pytest.mark.parametrize("case", list(DBC_EDITS))
def test_loop_refuses_dbc_that_cannot_carry_the_run(case, tmp_path):
    dbc = _edited_dbc(tmp_path, case)
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--dbc", str(dbc), "--out", str(out)], tmp_path)
    assert_input_error(proc, HARNESS[1], *DBC_EDITS[case][1])
    assert not out.exists()


@pytest.mark.parametrize("case", list(DBC_EDITS))
def test_dbc_report_shows_missing_headroom(case, tmp_path):
    dbc = _edited_dbc(tmp_path, case)
    proc, _ = timed(HARNESS[0], ["dbc-report", str(dbc)], tmp_path)
    assert_input_error(proc, HARNESS[1], *DBC_EDITS[case][1])
    assert "NOT" in proc.stdout, proc.stdout  # the report flags the signal (or counter) that does not fit


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_node_refuses_counter_width_mismatch(program, tmp_path, bus_kwargs):
    module, prog = program
    dbc = _edited_dbc(tmp_path, "counter-4-bits")
    proc, _ = timed(module, ["--dbc", str(dbc), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, "Counter", "CounterEcho")


def test_dbc_report_headroom_of_the_bundled_dbc(tmp_path):
    proc, _ = timed(HARNESS[0], ["dbc-report", "--json"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    import json
    rows = {r["signal"]: r for r in json.loads(proc.stdout)["headroom"]["signals"]}
    # the forcer's need: electronics.force_limit (1e6) over the 1 Hz split's drive; its range 1e11
    assert rows["HRG_FORCER.Fxc"]["need"] == 1e6 and rows["HRG_FORCER.Fxc"]["headroom"] == pytest.approx(1e5)
    assert rows["HRG_PICKOFF.Cx"]["headroom"] > 4
    assert all(r["ok"] for r in rows.values())


def test_dbc_report_forcer_need_from_the_split(tmp_path):
    """Issue 13, item 4: the forcer's need is the split's quadrature drive omega split sqrt(E) (x 1.5, with the
    amplitude hold) where that exceeds the saturation: 4.27e5 for a 3 Hz split at Table 1 (the 32-bit layout's
    +-2.1e5 clamped it and lost the loops); and the wrapped angles need half a period whatever the rotation."""
    import json
    proc, _ = timed(HARNESS[0], ["dbc-report", "--json", "--set", "plant.split_hz=3", "--set",
                                 "electronics.force_limit=2e5", "--set", "plant.rate_deg_s=1000",
                                 "--set", "run.duration_s=1000"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["headroom"]["signals"]
    fxc = [r for r in rows if r["signal"] == "HRG_FORCER.Fxc"][0]
    want = 1.5 * (2 * math.pi * 7412 * 2 * math.pi * 3 * math.sqrt(0.1) + (2 * math.pi * 7412) ** 2 * math.sqrt(0.1) / 1e5)
    assert fxc["need"] == pytest.approx(want) and fxc["need"] > 2.147e5 and fxc["ok"]
    theta = [r for r in rows if r["signal"] == "HRG_CTRL_TELEMETRY.Theta"]
    assert [r["need"] for r in theta] == pytest.approx([math.pi, math.radians(0.3 * 1000) * 0.01])
    assert all(r["ok"] for r in rows)


def test_long_rotations_fit_the_wrapped_angles(tmp_path):
    """20 deg/s for 120 s (2400 deg of input) saturated the old +-2147 deg AngleReadout; wrapped, it fits."""
    from hrg_controller.config import resolve_controller
    from hrg_emulator.config import resolve_emulator
    from hrg_wire import headroom
    from hrg_wire.contract import Contract
    flat = {"plant.rate_deg_s": 20.0, "run.duration_s": 120.0}
    values = run_values(resolve_emulator(flat), resolve_controller(flat))
    headroom.check(Contract.load(), values)   # ContractError for a signal that cannot carry the run
    rows = [r for r in headroom.report(Contract.load(), values) if r["signal"] == "HRG_CTRL_TELEMETRY.AngleReadout"]
    # wrapped, the readout needs half a period and the turn between two telemetry frames (20 deg/s x 10 ms), not
    # the 2400 deg turned in all; both fit its [-180, 180]
    assert [r["need"] for r in rows] == pytest.approx([180.0, 0.2]) and all(r["ok"] for r in rows), rows


def test_telemetry_too_slow_to_unwrap_the_angles_is_refused(tmp_path):
    """A DBC whose telemetry comes every 2 s: at 100 deg/s the readout turns 200 deg between two frames,
    more than the half period 180 deg a receiver can unwrap."""
    text = BUNDLED_DBC.read_text().replace('BA_ "GenMsgCycleTimeUs" BO_ 768 10000;', 'BA_ "GenMsgCycleTimeUs" BO_ 768 2000000;')
    dbc = tmp_path / "slow.dbc"
    dbc.write_text(text)
    proc, _ = timed(HARNESS[0], ["loop", "--dbc", str(dbc), "--set", "plant.rate_deg_s=100", "--out",
                                 str(tmp_path / "out")], tmp_path)
    assert_input_error(proc, HARNESS[1], "AngleReadout", "more often", "plant.rate_deg_s")


# -- plausibility ranges --------------------------------------------------------------------------------
@pytest.mark.parametrize("override, names", [
    ("plant.omega_hz=1e-300", ["plant.omega_hz", "100"]),
    ("plant.split_hz=1e300", ["plant.split_hz"]),
    ("plant.rate_deg_s=1e300", ["plant.rate_deg_s"]),
    ("run.duration_s=1e12", ["run.duration_s", "100000"]),
    ("plant.q_factor=1", ["plant.q_factor"]),
    ("plant.angular_gain=-1", ["plant.angular_gain"]),
    ("controller.gains.K_E=1e300", ["controller.gains.K_E"]),
    ("controller.estimates.omega_c=1e300", ["controller.estimates.omega_c"]),
], ids=["omega-tiny", "split-huge", "rate-huge", "duration-huge", "q-factor-1", "k-negative", "gain-huge",
        "estimate-huge"])
def test_loop_refuses_implausible_value(override, names, tmp_path):
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--set", override, "--out", str(out)], tmp_path)
    assert_input_error(proc, HARNESS[1], *names)
    assert not out.exists()


@pytest.mark.parametrize("overrides, names", [
    (["plant.omega_hz=1000", "plant.split_hz=200"], ["plant.split_hz", "plant.omega_hz"]),
    (["plant.q_factor=100", "plant.damping_split_per_s=1000"], ["plant.damping_split_per_s", "omega/Q"]),
    (["run.duration_s=100000", "run.trace_hz=1000"], ["run.duration_s", "run.trace_hz"]),
], ids=["split-above-10pc-of-omega", "negative-axis-damping", "trace-too-long"])
def test_loop_refuses_cross_key_conflict(overrides, names, tmp_path):
    out = tmp_path / "out"
    args = [a for o in overrides for a in ("--set", o)]
    proc, _ = timed(HARNESS[0], ["loop", *args, "--out", str(out)], tmp_path)
    assert_input_error(proc, HARNESS[1], *names)
    assert not out.exists()


def test_help_keys_states_ranges(tmp_path):
    proc = run(EMULATOR[0], ["--help-keys"], tmp_path)
    lines = {ln.split(" = ")[0].strip(): ln for ln in proc.stdout.splitlines()}
    assert "range [100, 100000]" in lines["plant.omega_hz"]
    assert "range (0, 100000]" in lines["run.duration_s"]
    proc = run(CONTROLLER[0], ["--help-keys"], tmp_path)
    lines = {ln.split(" = ")[0].strip(): ln for ln in proc.stdout.splitlines()}
    assert "range (0, 1e+09]" in lines["controller.gains.K_E"]


def _physical_keys():
    from hrg_controller.config import CONTROLLER_SCHEMA
    from hrg_emulator.config import SCHEMA
    return {**SCHEMA, **CONTROLLER_SCHEMA}


def test_every_physical_key_has_a_stated_range():
    """Every float key with a unit or a physical meaning has both bounds (or |x| <= another key)."""
    relative = {"plant.initial.Q", "controller.Q_cmd"}  # |Q| <= E, |Q_cmd| < E_cmd
    times = {"controller.theta_hold_until_s", "controller.compensation_from_s"}  # only compared with the clock
    for name, key in _physical_keys().items():
        if key.kind != "float" or name in relative | times:
            continue
        assert key.hi is not None, f"{name}: no upper bound"
        assert key.lo is not None or key.positive, f"{name}: no lower bound"
        assert key.why, f"{name}: bound without a reason"


def test_bounds_keep_everything_finite():
    """Each physical key at each end of its range (others at their defaults): if both sides and the DBC
    accept it, 0.1 s of the closed loop in one process stays finite."""
    from conftest import run_direct

    from hrg_controller.config import resolve_controller
    from hrg_emulator.config import resolve_emulator
    from hrg_wire import headroom
    from hrg_wire.contract import Contract, ContractError
    from hrg_node.scenario import ScenarioError
    contract = Contract.load()
    tried = 0
    for name, key in _physical_keys().items():
        if key.kind != "float" or name.startswith("run.") or name.startswith("electronics.adc"):
            continue
        for value in (key.lo, key.hi):
            if value is None or not math.isfinite(value):
                continue
            flat = {name: value, "run.duration_s": 0.1}
            try:
                headroom.check(contract, run_values(resolve_emulator(flat), resolve_controller(flat)))
            except (ScenarioError, ContractError):  # refused by a cross-key or headroom check: fine
                continue
            ctl, emu, _ = run_direct(flat, every=10)
            for tr in (ctl, emu):
                for sig, arr in tr.items():
                    assert all(math.isfinite(v) for v in arr), f"{name}={value:g}: {sig} not finite"
            tried += 1
    assert tried > 40


def test_paper_observer_gain_that_diverges_is_refused(tmp_path):
    out = tmp_path / "out"
    proc, _ = timed(HARNESS[0], ["loop", "--set", "controller.estimator=paper", "--set", "controller.gains.K3=1e5",
                                 "--out", str(out)], tmp_path)
    assert_input_error(proc, HARNESS[1], "controller.gains.K3", "run.cycle_hz", "2e+04")
    assert not out.exists()


@pytest.mark.parametrize("gains", [("K3", "K4"), ("K1", "K2")], ids=["omega-observer", "tau-observer"])
def test_paper_observer_at_its_gain_bound_stays_finite(gains):
    """The largest observer gains the check lets through (E_cmd K h = 1), after the paper's start-up stage
    (30 s at 10x the loop gains: Q at Q_cmd > 0, as eq. 14 asks; in a cold start Q is still -0.01 at 10 s and
    the omega observer's error grows at |Q| K3 = 200 1/s whatever the discretisation), through the omega
    (10-50 s) and into the tau (50-120 s) observer window: everything finite."""
    from conftest import run_direct

    from hrg_controller.config import MAX_OBSERVER_STEP
    from hrg_rig.staging import STARTUP_GAIN, STARTUP_S
    bound = MAX_OBSERVER_STEP / (0.1 / 2000.0)
    flat = {"controller.estimator": "paper", "run.duration_s": STARTUP_S + 60.0, "controller.startup_s": STARTUP_S,
            "controller.startup_gain": STARTUP_GAIN, **{f"controller.gains.{g}": bound for g in gains}}
    ctl, emu, _ = run_direct(flat, every=20)
    for tr in (ctl, emu):
        for sig, arr in tr.items():
            assert all(math.isfinite(v) for v in arr), f"{gains}={bound:g}: {sig} not finite"
